"""A2SI: the whole image-to-point-cloud registration model (one image, one cloud per pass).

Pipeline of ``A2SI.forward`` (no depth, no ground truth, nothing but the image and the cloud):

    image (1, Cin, H, W) --ImageBackbone--> img_feats_c (1, Cc, H/8, W/8), img_feats_f
         [Phase on]  --PhaseMapExtractor--> fused img_feats_c
    image patches: img_feats_c average-pooled onto every grid of ``interaction.image_levels``
         (e.g. 24x32, 12x16, 6x8), concatenated -> (M, Cc); each patch keeps its level, grid
         cell and pixel box; + Fourier encoding of its normalised centre, projected to d
    cloud pyramid --KPFCNN--> pcd_feats_c (N_c, Cc') at the superpoints, pcd_feats_f (N_f, Cf)
         + Fourier encoding of the centred superpoint coordinates, projected to d
    [RAI on]  IterativeAgentsSelection -> agents -> ReliableAgentsInteraction
    [RAI off] BaselineTransformer ([self, cross] x 3)
    output projections, L2-normalised coarse and fine features -> ModelOutputs

``A2SI.match(outputs)`` then runs coarse patch matching and fine pixel-to-point matching;
PnP lives in ``a2si_core.pnp`` and the user-facing pipeline in ``a2si_core.registrar``.
``prepare_inputs`` does the numpy side (validation, resize with K scaled, grayscale, mean
subtraction, point pyramid, with the cloud's colours when ``point.use_color``).

Over 400 lines on purpose: the model (``A2SI``, about 200 lines) with its interface, the
input preparation it requires (``prepare_inputs`` and the validators, about 180) and the
output types it returns; one file shows what goes in, what comes out and what runs between."""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from a2si_core.config import MatchingConfig, ModelConfig
from a2si_core.model.agents import AgentOutputs, IterativeAgentsSelection
from a2si_core.model.image_backbone import ImageBackbone
from a2si_core.model.pretrained_backbone import PretrainedImageBackbone
from a2si_core.model.interaction import BaselineTransformer, ReliableAgentsInteraction
from a2si_core.model.matching import (CoarseMatches, FineMatches, coarse_matching,
                                      fine_matching, patch_pixel_indices)
from a2si_core.model.phase import PhaseMapExtractor
from a2si_core.model.point_backbone import (KPFCNN, PointPyramid, build_point_pyramid,
                                            superpoint_patches)
from a2si_core.model.positional import (FourierPositionalEncoding, center_points,
                                        normalize_pixel_coords)

log = logging.getLogger(__name__)

_NORMALIZE_EPS = 1e-12   # F.normalize's default: only guards an all-zero feature vector


# --------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------

@dataclass
class ModelInputs:
    """One image-cloud pair, ready for ``A2SI.forward``.

    image: (1, Cin, H, W) float32, the network input (``cfg.image_size``), mean-subtracted for the
        ResNet encoder, [0, 1] for a pretrained one.
    K: (3, 3) float64 intrinsics at the network input resolution.
    pyramid: PointPyramid of the cleaned cloud (level 0 = the fine points).
    original_size: (H0, W0) of the caller's image.
    scale: (sx, sy) network pixels per original pixel.
    num_invalid_points: NaN/Inf rows removed from the caller's cloud.
    """
    image: torch.Tensor
    K: np.ndarray
    pyramid: PointPyramid
    original_size: tuple[int, int]
    scale: tuple[float, float]
    num_invalid_points: int = 0

    def to(self, device: str | torch.device) -> "ModelInputs":
        """A copy with the image and pyramid tensors on ``device`` (K and the sizes stay on CPU)."""
        return ModelInputs(self.image.to(device), self.K, self.pyramid.to(device),
                           self.original_size, self.scale, self.num_invalid_points)


def finest_grid(cfg: ModelConfig) -> tuple[int, int]:
    """(rows, cols) of the densest image patch grid: an image needs at least that many pixels."""
    return (max(g[0] for g in cfg.interaction.image_levels),
            max(g[1] for g in cfg.interaction.image_levels))


def validate_image(image) -> np.ndarray:
    """The caller's image checked: a uint8 HxWx3 RGB or HxW array (HxWx1 is squeezed to HxW);
    ValueError naming what is wrong otherwise."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8 (HxWx3 RGB or HxW), got dtype {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        raise ValueError(f"image must be HxWx3 RGB or HxW grayscale, got shape {image.shape}")
    return image


def validate_intrinsics(K) -> np.ndarray:
    """``K`` as a float64 3x3 array, checked: real and finite, non-singular, positive focal
    lengths, last row [0, 0, 1]; ValueError naming what is wrong otherwise."""
    K = np.asarray(K)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3x3, got shape {K.shape}")
    if not np.issubdtype(K.dtype, np.number) or np.iscomplexobj(K):
        raise ValueError(f"K must be real numbers, got dtype {K.dtype}")
    K = K.astype(np.float64)
    if not np.isfinite(K).all():
        raise ValueError("K contains NaN or Inf")
    if abs(np.linalg.det(K)) < 1e-12 or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K is singular or has non-positive focal lengths: {K.tolist()}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"K's last row must be [0, 0, 1], got {K[2].tolist()}")
    return K


def validate_points(points) -> tuple[np.ndarray, int]:
    """-> (finite points as float32 (N, 3), number of NaN/Inf rows removed)."""
    if not isinstance(points, np.ndarray):
        raise ValueError(f"points must be a numpy array, got {type(points).__name__}")
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be Nx3, got shape {points.shape}")
    if not np.issubdtype(points.dtype, np.floating):
        raise ValueError(f"points must be float32 or float64, got dtype {points.dtype}")
    if points.shape[0] == 0:
        raise ValueError("point cloud is empty")
    finite = np.isfinite(points).all(axis=1)
    if not finite.any():
        raise ValueError(f"point cloud has no finite points (all {points.shape[0]} are NaN/Inf)")
    removed = int((~finite).sum())
    if removed:
        log.warning("removed %d NaN/Inf points of %d", removed, points.shape[0])
    return np.ascontiguousarray(points[finite], dtype=np.float32), removed


def validate_colors(colors, points: np.ndarray) -> np.ndarray:
    """Per-point colours of a cloud -> (N', 3) float32 RGB in [0, 1] of its finite rows.

    Args:
        colors: (N, 3) RGB, uint8 (0-255) or float (0-1), row i the colour of ``points[i]``.
        points: the caller's (N, 3) cloud, already checked by ``validate_points``; rows with
            NaN/Inf are dropped from the colours as from the points (their colours are not
            checked: a depth camera's organised cloud may mark invalid pixels in both).

    Raises:
        ValueError naming the problem: not an array, wrong shape or row count, another dtype,
        NaN/Inf or values outside [0, 1] in float colours.
    """
    if not isinstance(colors, np.ndarray):
        raise ValueError(f"colors must be a numpy array, got {type(colors).__name__}")
    if colors.ndim != 2 or colors.shape[1] != 3:
        raise ValueError(f"colors must be Nx3 RGB, got shape {colors.shape}")
    if len(colors) != len(points):
        raise ValueError(f"colors has {len(colors)} rows but the cloud has {len(points)} points")
    colors = colors[np.isfinite(points).all(axis=1)]
    if colors.dtype == np.uint8:
        return colors.astype(np.float32) / np.float32(255.0)
    if not np.issubdtype(colors.dtype, np.floating):
        raise ValueError(f"colors must be uint8 (0-255) or float (0-1), got dtype {colors.dtype}")
    if not np.isfinite(colors).all():
        raise ValueError("colors contain NaN or Inf")
    if colors.min() < 0.0 or colors.max() > 1.0:
        raise ValueError(f"float colors must lie in [0, 1], got values in [{colors.min():g}, "
                         f"{colors.max():g}] (pass 0-255 colours as uint8)")
    return colors.astype(np.float32)


def validate_pair(image, K, points, cfg: ModelConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Check one pair; -> (image, K float64, finite points float32, NaN/Inf rows removed).

    Raises:
        ValueError naming the problem for every malformed input.
    """
    image = validate_image(image)
    K = validate_intrinsics(K)
    points, removed = validate_points(points)
    h0, w0 = image.shape[:2]
    rows, cols = finest_grid(cfg)
    if h0 < rows or w0 < cols:
        raise ValueError(f"image {h0}x{w0} is smaller than the coarse patch grid {rows}x{cols}")
    return image, K, points, removed


def prepare_image(image: np.ndarray, K: np.ndarray, cfg: ModelConfig
                  ) -> tuple[torch.Tensor, np.ndarray, tuple[float, float]]:
    """Validated image -> network input (1, Cin, H, W), K at that resolution, (sx, sy)."""
    h0, w0 = image.shape[:2]
    h, w = cfg.image_size
    if cfg.image.in_channels == 1 and image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    elif cfg.image.in_channels == 3 and image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    if (h0, w0) != (h, w):
        shrink = h < h0 or w < w0
        image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    sx, sy = w / w0, h / h0
    # Pixel-centre convention: original pixel u maps to (u + 0.5) * s - 0.5.
    S = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    img = torch.from_numpy(np.ascontiguousarray(image)).float().div_(255.0)
    img = img[None] if img.dim() == 2 else img.permute(2, 0, 1)                 # (Cin, H, W)
    if cfg.image.encoder == "resnet":
        # Per-image mean subtraction (the baseline's "mean subtracted" input): a global
        # brightness offset does not reach the network. A pretrained encoder gets the [0, 1]
        # image its BatchNorm statistics were computed on (the phase map is the same either
        # way: removing the mean only zeroes the DC term, whose phase is 0 in both cases).
        img = img - img.mean(dim=(1, 2), keepdim=True)
    return img[None], S @ K, (sx, sy)                                            # (1, Cin, H, W)


def prepare_inputs(image: np.ndarray, K: np.ndarray, points: np.ndarray, cfg: ModelConfig,
                   colors: np.ndarray | None = None) -> ModelInputs:
    """Validate and pre-process one pair on the CPU.

    Args:
        image: HxWx3 uint8 RGB or HxW uint8, any size at least the finest patch grid.
        K: 3x3 intrinsics of ``image``.
        points: Nx3 float cloud; NaN/Inf rows are dropped (counted in the result).
        cfg: ModelConfig (image_size, image.in_channels, point backbone).
        colors: optional Nx3 per-point RGB, uint8 or float in [0, 1] (``validate_colors``);
            always validated, used only with ``cfg.point.use_color``.

    Returns:
        ModelInputs (CPU tensors).

    Raises:
        ValueError naming the problem for every malformed input.
    """
    image, K, finite_points, removed = validate_pair(image, K, points, cfg)
    if colors is not None:
        colors = validate_colors(colors, points)
    img, K_net, scale = prepare_image(image, K, cfg)
    pyramid = build_point_pyramid(finite_points, cfg.point, colors)
    return ModelInputs(image=img, K=K_net, pyramid=pyramid, original_size=image.shape[:2],
                       scale=scale, num_invalid_points=removed)


# --------------------------------------------------------------------------------------------
# Outputs
# --------------------------------------------------------------------------------------------

@dataclass
class ModelOutputs:
    """Everything ``forward`` computes for one pair. C = interaction.d_model, Cf = fine width.

    Image patches (all levels concatenated, level 0 first; M = sum of gh*gw):
        img_feats_c: (M, C) L2-normalised coarse features after the interaction.
        img_patch_level: (M,) long index into ``interaction.image_levels``.
        img_patch_cell: (M, 2) long (row, col) of the patch in its level's grid.
        img_patch_boxes: (M, 4) long pixel box (u0, v0, u1, v1), half-open, network input.
        img_patch_centers: (M, 2) float (u, v) box centres, network input pixels.
    Superpoints (the last pyramid level):
        pcd_feats_c: (N_c, C) L2-normalised coarse features after the interaction.
        pcd_points_c: (N_c, 3) superpoint coordinates (cloud frame).
        pcd_patch_indices: (N_c, P) long into the fine points, nearest first, padded with N_f.
        pcd_patch_mask: (N_c,) bool, patches with at least ``patch_min_points`` points.
    Fine level:
        img_feats_f: (Cf, H_f, W_f) L2-normalised (over channels) fine image map,
            H_f = H / image.fine_stride.
        img_coords_f: (H_f * W_f, 2) float (u, v) network-input pixel of every fine cell.
        pcd_feats_f: (N_f, Cf) L2-normalised fine point features.
        pcd_points_f: (N_f, 3) fine point coordinates (pyramid level ``point.fine_stage``).
    Other:
        agents: AgentOutputs (RAI variants) or None (M1/M2).
        image_size: (H, W) of the network input.
        timings_ms: per-stage wall time of this forward pass.
    """
    img_feats_c: torch.Tensor
    img_patch_level: torch.Tensor
    img_patch_cell: torch.Tensor
    img_patch_boxes: torch.Tensor
    img_patch_centers: torch.Tensor
    pcd_feats_c: torch.Tensor
    pcd_points_c: torch.Tensor
    pcd_patch_indices: torch.Tensor
    pcd_patch_mask: torch.Tensor
    img_feats_f: torch.Tensor
    img_coords_f: torch.Tensor
    pcd_feats_f: torch.Tensor
    pcd_points_f: torch.Tensor
    agents: AgentOutputs | None
    image_size: tuple[int, int]
    timings_ms: dict[str, float] = field(default_factory=dict)


@dataclass
class Correspondences:
    """Fine pixel-to-point matches of one pair (network-input pixels)."""
    pixels: torch.Tensor         # (F, 2) float (u, v) at the network input
    points: torch.Tensor         # (F, 3) fine point coordinates, cloud frame
    point_indices: torch.Tensor  # (F,) long into the fine points
    pixel_indices: torch.Tensor  # (F,) long into the flattened fine map
    scores: torch.Tensor         # (F,) cosine similarity
    pair_indices: torch.Tensor   # (F,) long into ``coarse``: the patch pair each came from
    coarse: CoarseMatches        # the patch pairs they came from


def _normalize_channels(x: torch.Tensor) -> torch.Tensor:
    """``F.normalize(x, dim=0)`` (same epsilon) for a (C, H, W) map, 6x faster on CPU.

    ``F.normalize``'s vector norm over the outer dimension of a large map is a strided
    reduction; a sum of squares over dim 0 is a contiguous one. Equal up to float rounding.
    """
    return x / x.square().sum(dim=0, keepdim=True).sqrt().clamp_min(_NORMALIZE_EPS)


class _StageTimer:
    """Wall time per stage; synchronises CUDA so GPU stages are not under-counted."""

    def __init__(self, device: torch.device, sink: dict[str, float]):
        self.sync = device.type == "cuda"
        self.sink = sink
        self.last = self._now()

    def _now(self) -> float:
        if self.sync:
            torch.cuda.synchronize()
        return time.perf_counter()

    def mark(self, name: str) -> None:
        now = self._now()
        self.sink[name] = self.sink.get(name, 0.0) + 1000.0 * (now - self.last)
        self.last = now


# --------------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------------

class A2SI(nn.Module):
    """A2SI (or, by variant, the 2D3D-MATR baseline M1) as one module."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self._check_config(cfg)
        self.cfg = cfg
        ic, d = cfg.interaction, cfg.interaction.d_model
        self.image_backbone = (ImageBackbone(cfg.image) if cfg.image.encoder == "resnet"
                               else PretrainedImageBackbone(cfg.image))
        self.phase = (PhaseMapExtractor(cfg.phase, cfg.image.in_channels, cfg.image.coarse_channels)
                      if cfg.phase.enabled else None)
        self.point_backbone = KPFCNN(cfg.point)
        self.img_in_proj = nn.Linear(cfg.image.coarse_channels, d)
        self.pcd_in_proj = nn.Linear(cfg.point.coarse_channels, d)
        self.img_pos = FourierPositionalEncoding(2, ic.pos_freqs, d)
        self.pcd_pos = FourierPositionalEncoding(3, ic.pos_freqs, d)
        if ic.kind == "rai":
            self.agents = IterativeAgentsSelection(cfg.agents, d, ic.num_heads, ic.ffn_dim,
                                                   ic.dropout)
            self.interaction = ReliableAgentsInteraction(ic)
        else:
            self.agents = None
            self.interaction = BaselineTransformer(ic)
        self.img_out_proj = nn.Linear(d, d)
        self.pcd_out_proj = nn.Linear(d, d)
        self._patch_cache: dict = {}

    @staticmethod
    def _check_config(cfg: ModelConfig) -> None:
        h, w = cfg.image_size
        if h % 8 or w % 8:
            raise ValueError(f"image_size {h}x{w} must be multiples of 8 (coarse map at 1/8)")
        for gh, gw in cfg.interaction.image_levels:
            if h % gh or w % gw:
                raise ValueError(f"image level {gh}x{gw} does not divide image_size {h}x{w}")
            if gh > h // 8 or gw > w // 8:
                raise ValueError(f"image level {gh}x{gw} is finer than the coarse map "
                                 f"{h // 8}x{w // 8}")
        if cfg.image.fine_channels != cfg.point.fine_channels:
            raise ValueError(f"image.fine_channels ({cfg.image.fine_channels}) must equal "
                             f"point.fine_channels ({cfg.point.fine_channels}): fine matching "
                             f"compares them")
        if cfg.interaction.kind not in ("rai", "transformer"):
            raise ValueError(f"unknown interaction kind '{cfg.interaction.kind}'")

    def set_agent_stage(self, stage: int) -> None:
        """Tri-stage schedule hook (1 warm-up, 2 rewards-guided, 3 optimal); a no-op for M1/M2."""
        if self.agents is not None:
            self.agents.set_stage(stage)

    # ----------------------------------------------------------------------------------------

    def _image_patches(self, height: int, width: int, device: torch.device):
        """Static patch layout for one input size: level, cell, box, centre, fine-cell coords."""
        key = (height, width, str(device))
        if key not in self._patch_cache:
            levels, cells, boxes = [], [], []
            for level, (gh, gw) in enumerate(self.cfg.interaction.image_levels):
                ch, cw = height // gh, width // gw
                rr, cc = torch.meshgrid(torch.arange(gh), torch.arange(gw), indexing="ij")
                rr, cc = rr.reshape(-1), cc.reshape(-1)
                levels.append(torch.full((gh * gw,), level, dtype=torch.long))
                cells.append(torch.stack([rr, cc], dim=1))
                boxes.append(torch.stack([cc * cw, rr * ch, (cc + 1) * cw, (rr + 1) * ch], dim=1))
            boxes_t = torch.cat(boxes)
            centers = (boxes_t[:, :2] + boxes_t[:, 2:]).float() / 2.0 - 0.5
            fs = self.cfg.image.fine_stride
            hf, wf = height // fs, width // fs
            rows, cols = torch.meshgrid(torch.arange(hf), torch.arange(wf), indexing="ij")
            coords_f = torch.stack([cols, rows], dim=-1).reshape(-1, 2).float()
            coords_f = (coords_f + 0.5) * fs - 0.5                    # cell centre, input pixels
            self._patch_cache[key] = tuple(t.to(device) for t in (
                torch.cat(levels), torch.cat(cells), boxes_t, centers, coords_f))
        return self._patch_cache[key]

    def encode_image(self, image: torch.Tensor, timings: dict[str, float] | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """Image backbone (+ phase fusion); lets a caller overlap it with the point pyramid.

        Args:
            image: (1, Cin, H, W) float32 network input (``cfg.image_size``).
            timings: optional dict receiving "image_backbone" and "phase" (ms).

        Returns:
            img_feats_c: (1, Cc, H/8, W/8) coarse map (phase-fused when Phase is on).
            img_feats_f: (1, Cf, H/fine_stride, W/fine_stride) fine map.
        """
        if image.dim() != 4 or image.shape[0] != 1:
            raise ValueError(f"A2SI takes one image (1, Cin, H, W), got {tuple(image.shape)}")
        height, width = image.shape[-2:]
        if (height, width) != tuple(self.cfg.image_size):
            raise ValueError(f"image is {height}x{width}, the model expects image_size "
                             f"{self.cfg.image_size[0]}x{self.cfg.image_size[1]} (prepare_inputs resizes)")
        timer = _StageTimer(image.device, timings if timings is not None else {})
        img_feats_c, img_feats_f = self.image_backbone(image)   # (1,Cc,H/8,W/8), (1,Cf,Hf,Wf)
        timer.mark("image_backbone")
        if self.phase is not None:
            img_feats_c = self.phase(image, img_feats_c)
            timer.mark("phase")
        return img_feats_c, img_feats_f

    def forward(self, inputs: ModelInputs,
                image_features: tuple[torch.Tensor, torch.Tensor] | None = None) -> ModelOutputs:
        """Features, agents and interaction for one pair.

        Args:
            inputs: ModelInputs on the model's device:
                image (1, Cin, H, W) float32; pyramid with ``point.num_stages`` levels
                (level l: points (N_l, 3), neighbours, subsampling, upsampling indices).
                ``K`` and the original size are not used here (PnP and the caller need them).
            image_features: ``encode_image(inputs.image)`` if the caller already ran it.

        Returns:
            ModelOutputs (see its docstring for every field's shape).
        """
        image, pyramid = inputs.image, inputs.pyramid
        timings: dict[str, float] = {}
        if image_features is None:
            image_features = self.encode_image(image, timings)
        img_feats_c, img_feats_f = image_features
        height, width = image.shape[-2:]
        timer = _StageTimer(image.device, timings)
        pcd_feats_c, pcd_feats_f = self.point_backbone(pyramid)   # (N_c, Cc'), (N_f, Cf)
        timer.mark("point_backbone")

        patch_level, patch_cell, patch_boxes, patch_centers, coords_f = self._image_patches(
            height, width, image.device)
        img_patches = torch.cat([
            F.adaptive_avg_pool2d(img_feats_c, (gh, gw)).flatten(2)[0].T     # (gh*gw, Cc)
            for gh, gw in self.cfg.interaction.image_levels])                # (M, Cc)
        points_c = pyramid.points[-1]                                        # (N_c, 3)
        points_f = pyramid.points[self.cfg.point.fine_stage]                 # (N_f, 3)
        img_c = self.img_in_proj(img_patches) + self.img_pos(
            normalize_pixel_coords(patch_centers, height, width))           # (M, C)
        pcd_c = self.pcd_in_proj(pcd_feats_c) + self.pcd_pos(center_points(points_c))  # (N_c, C)
        patch_indices, patch_mask = superpoint_patches(
            points_f, points_c, self.cfg.point.patch_max_points, self.cfg.point.patch_min_points)
        timer.mark("patches")

        agent_outputs = None
        if self.agents is not None:
            agents, agent_bias, agent_outputs = self.agents(img_c, pcd_c)   # (k, C), (k,)
            timer.mark("agents")
            img_c, pcd_c = self.interaction(img_c, pcd_c, agents, agent_bias)
        else:
            img_c, pcd_c = self.interaction(img_c, pcd_c)
        timer.mark("interaction")
        img_c = F.normalize(self.img_out_proj(img_c), dim=-1)
        pcd_c = F.normalize(self.pcd_out_proj(pcd_c), dim=-1)
        img_f = _normalize_channels(img_feats_f[0])                           # (Cf, Hf, Wf)
        pcd_f = F.normalize(pcd_feats_f, dim=-1)                              # (N_f, Cf)
        timer.mark("heads")
        return ModelOutputs(
            img_feats_c=img_c, img_patch_level=patch_level, img_patch_cell=patch_cell,
            img_patch_boxes=patch_boxes, img_patch_centers=patch_centers,
            pcd_feats_c=pcd_c, pcd_points_c=points_c, pcd_patch_indices=patch_indices,
            pcd_patch_mask=patch_mask, img_feats_f=img_f, img_coords_f=coords_f,
            pcd_feats_f=pcd_f, pcd_points_f=points_f, agents=agent_outputs,
            image_size=(height, width), timings_ms=timings)

    def _patch_pixels(self, outputs: ModelOutputs, pixel_stride: int):
        """(M, P_i) fine-map cells of every image patch (padded with H_f*W_f) and their mask."""
        _, hf, wf = outputs.img_feats_f.shape
        device = outputs.img_patch_boxes.device
        key = ("pixels", outputs.image_size, hf, wf, pixel_stride, str(device))
        if key not in self._patch_cache:
            self._patch_cache[key] = patch_pixel_indices(
                outputs.img_patch_boxes, (hf, wf), self.cfg.image.fine_stride, pixel_stride)
        return self._patch_cache[key]

    @torch.no_grad()
    def match(self, outputs: ModelOutputs, cfg: MatchingConfig | None = None) -> Correspondences:
        """Coarse patch matching then fine pixel-to-point matching.

        Args:
            outputs: this model's ModelOutputs.
            cfg: matching settings; None for the model's ``cfg.matching``.

        Adds "coarse_matching" and "fine_matching" to ``outputs.timings_ms``.
        """
        cfg = cfg or self.cfg.matching
        timer = _StageTimer(outputs.img_feats_c.device, outputs.timings_ms)
        coarse = coarse_matching(outputs.img_feats_c, outputs.pcd_feats_c, outputs.pcd_patch_mask,
                                 cfg)
        timer.mark("coarse_matching")
        pixels, pixel_mask = self._patch_pixels(outputs, cfg.fine_pixel_stride)
        img_f = outputs.img_feats_f.flatten(1).T                              # (Hf*Wf, Cf)
        fine: FineMatches = fine_matching(img_f, outputs.pcd_feats_f, pixels, pixel_mask,
                                          outputs.pcd_patch_indices, coarse, cfg)
        timer.mark("fine_matching")
        return Correspondences(pixels=outputs.img_coords_f[fine.pixel_indices],
                               points=outputs.pcd_points_f[fine.point_indices],
                               point_indices=fine.point_indices, pixel_indices=fine.pixel_indices,
                               scores=fine.scores, pair_indices=fine.pair_indices,
                               coarse=coarse)
