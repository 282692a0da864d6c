"""Training pairs with novel views, map crops and photometric augmentation mixed in.

``TrainingMix`` wraps the ``PairSample``s of one data source (a real image and a fragment)
and, for every sample, draws from a generator seeded by (seed, stream, epoch, index):

- with probability ``novel_views`` the image becomes a **novel view**: the fused coloured map
  of the source's training frames rendered from a pose near the image's recorded one
  (``a2si_core.data.novel_views``), with its rendered depth as the GT depth. Paired with the
  sample's fragment, the pose must also leave ``min_overlap`` of the view covered by the
  fragment (the pair protocol's overlap); no such pose in ``perturb.max_tries`` draws keeps
  the real image;
- with probability ``map_crops`` the cloud becomes a **map crop**: the fused map at the map
  voxel size cut to the camera's frustum around a prior near the (real or novel) camera
  (``a2si_core.data.map_crops``), in that prior's camera frame, as the node registers a crop
  (``Registrar.register(prior=...)``: the frame of every fragment, not the map's);
- with ``photometric`` set, the image (real or rendered) is **photometrically augmented**.

So a sample is one of: real image + fragment (the base pair), novel view + fragment, novel view
+ map crop, real image + map crop. The draws depend on the epoch (``set_epoch``), so each
epoch sees new views, and on nothing else: the same (seed, stream, epoch, index) gives the same
sample, which keeps a resumed run exact. The sample's ``name`` is the base pair's with
``+novel`` and/or ``+map`` appended for what was replaced.

The maps are fused from the frames the reader selects (the training frames only, never
validation frames), one per sequence, on first use, and cached under ``cache_dir``.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np
from scipy.spatial import cKDTree

from a2si_core.data.fragments import FUSION_STRIDE, MAX_DEPTH, OVERLAP_RADIUS, VOXEL_SIZE
from a2si_core.data.map_crops import MapCropConfig, crop_map
from a2si_core.data.novel_views import (RENDER_VOXEL_SIZE, ColoredCloud, PerturbConfig,
                                        RenderConfig, RenderedView, fuse_colored_cloud,
                                        perturbed_view)
from a2si_core.data.photometric import PhotometricConfig, photometric_augment
from a2si_core.data.prepare import OVERLAP_PIXEL_STRIDE, PairSample
from a2si_core.data.readers import Frame, Sequence
from a2si_core.geometry import backproject_depth, invert_transform, transform_points

MAP_CACHE_FORMAT = "a2si-colour-map/1"
# The 7-Scenes pair threshold: a novel view keeps its fragment when the fragment covers this
# share of the view, as a real pair must.
NOVEL_MIN_OVERLAP = 0.5


@dataclass
class MixConfig:
    """What ``TrainingMix`` replaces, and how the replacements are made."""
    novel_views: float = 0.0            # probability that a sample's image is a novel view
    map_crops: float = 0.0              # probability that a sample's cloud is a map crop
    photometric: PhotometricConfig | None = None    # None: images are not augmented
    render_voxel_size: float = RENDER_VOXEL_SIZE    # metres; the map novel views are rendered from
    map_voxel_size: float = VOXEL_SIZE  # metres; map crops' spacing (a2si-bag-convert's map voxel)
    # Every n-th selected frame is fused into the maps: 30 Hz frames repeat each other, and
    # loading (depth registration) dominates the fusion's cost.
    fusion_frame_stride: int = 2
    min_overlap: float = NOVEL_MIN_OVERLAP  # fragment coverage a novel view needs to keep it
    perturb: PerturbConfig = field(default_factory=PerturbConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    crop: MapCropConfig = field(default_factory=MapCropConfig)

    def __post_init__(self):
        for name in ("novel_views", "map_crops", "min_overlap"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {value!r}")
        if not (self.render_voxel_size > 0 and self.map_voxel_size >= self.render_voxel_size):
            raise ValueError(f"need 0 < render_voxel_size <= map_voxel_size, got "
                             f"{self.render_voxel_size}, {self.map_voxel_size}")
        if self.fusion_frame_stride < 1:
            raise ValueError(f"fusion_frame_stride must be >= 1, got {self.fusion_frame_stride}")


@dataclass
class SequenceMap:
    """One sequence's training frames and the maps fused from them.

    frames: frame index -> Frame (GT pose of every selected frame, fused or not).
    cloud: coloured cloud at the render voxel size (world frame).
    map_points: (M,3) float32, the map crops are cut from (world = map frame).
    map_colors: (M,3) uint8 RGB of ``map_points`` (a crop's point colours).
    """
    frames: dict[int, Frame]
    cloud: ColoredCloud
    map_points: np.ndarray
    map_colors: np.ndarray


class SceneMaps:
    """The fused maps of some sequences, built on first use (cached on disk with
    ``cache_dir``: equal frames and settings reuse the file).

    root: the raw root the sequences were read from (part of the cache key); sequences:
    e.g. ``reader.sequences()``, holding only the frames a map may be fused from.
    """

    def __init__(self, root: str | Path, sequences: Iterable[Sequence], cfg: MixConfig,
                 cache_dir: str | Path | None = None, progress: bool = False):
        self.root = Path(root)
        self.cfg = cfg
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.progress = progress
        self.sequences = {(s.scene, s.name): s for s in sequences}
        self._maps: dict[tuple[str, str], SequenceMap] = {}

    def get(self, scene: str, seq: str) -> SequenceMap:
        """The fused map of ``scene``/``seq``, fused (or read from the cache) on first use and kept;
        ValueError when none of its frames were selected."""
        key = (scene, seq)
        if key not in self._maps:
            if key not in self.sequences:
                raise ValueError(f"no selected frames of {scene}/{seq} under '{self.root}' to "
                                 f"fuse a map from (check the split and frame selection)")
            sequence = self.sequences[key]
            cloud = self._cloud(sequence.scene, sequence.name,
                                sequence.frames[::self.cfg.fusion_frame_stride])
            coarse = cloud.downsample(self.cfg.map_voxel_size)
            self._maps[key] = SequenceMap({f.index: f for f in sequence.frames}, cloud,
                                          coarse.points, coarse.colors)
        return self._maps[key]

    def _cloud(self, scene: str, seq: str, frames: list[Frame]) -> ColoredCloud:
        voxel = self.cfg.render_voxel_size
        path = None
        if self.cache_dir is not None:
            digest = hashlib.sha1(json.dumps(
                {"format": MAP_CACHE_FORMAT, "root": str(self.root.resolve()), "scene": scene,
                 "seq": seq, "frames": [f.index for f in frames], "voxel_size": voxel,
                 "max_depth": MAX_DEPTH, "pixel_stride": FUSION_STRIDE},
                sort_keys=True).encode()).hexdigest()[:12]
            path = self.cache_dir / "maps" / f"{scene}-{seq}-{digest}.npz"
            if path.is_file():
                with np.load(path) as d:
                    return ColoredCloud(d["points"], d["colors"], d["counts"], voxel)
        cloud = fuse_colored_cloud(frames, voxel, MAX_DEPTH, FUSION_STRIDE, self.progress)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.npz")
            np.savez(tmp, points=cloud.points, colors=cloud.colors, counts=cloud.counts)
            os.replace(tmp, path)
        return cloud


def cloud_overlap(depth: np.ndarray, K: np.ndarray, T_cam_from_cloud: np.ndarray,
                  tree: cKDTree, pixel_stride: int = OVERLAP_PIXEL_STRIDE) -> float:
    """The pair protocol's overlap: share of the image's valid depth pixels (every
    ``pixel_stride``-th) with a cloud point (``tree``, cloud frame) within OVERLAP_RADIUS."""
    pts, _ = backproject_depth(depth, K, stride=pixel_stride)
    if len(pts) == 0:
        return 0.0
    dist, _ = tree.query(transform_points(invert_transform(T_cam_from_cloud), pts), k=1,
                         distance_upper_bound=OVERLAP_RADIUS)
    return float(np.count_nonzero(np.isfinite(dist))) / len(pts)


class TrainingMix:
    """Map-style dataset of ``PairSample``: ``base``'s pairs with novel views, map crops and
    photometric augmentation mixed in (see the module docstring).

    base: indexable PairSamples of one source (e.g. a PairDataset), whose scene/seq/
    image_index name frames of ``maps``. stream: distinguishes several mixes under one seed.
    """

    def __init__(self, base, maps: SceneMaps, cfg: MixConfig, seed: int = 0, stream: int = 0):
        self.base = base
        self.maps = maps
        self.cfg = cfg
        self.seed = seed
        self.stream = stream
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.base)

    def set_epoch(self, epoch: int) -> None:
        """Draw the next samples for ``epoch`` (every epoch sees other views)."""
        self.epoch = int(epoch)

    def __getitem__(self, i: int) -> PairSample:
        s = self.base[i]
        rng = np.random.default_rng([self.seed, self.stream, self.epoch, int(i) % len(self)])
        novel, crop = rng.random(2) < (self.cfg.novel_views, self.cfg.map_crops)
        image, depth, points, colors, name = s.image, s.depth, s.points, s.colors, s.name
        T_cam_from_cloud, overlap, fragment_frames = (s.T_cam_from_cloud, s.overlap,
                                                      s.fragment_frames)
        if novel or crop:
            seqmap = self.maps.get(s.scene, s.seq)
            if s.image_index not in seqmap.frames:
                raise ValueError(f"pair {s.name}: image frame {s.image_index} is not among the "
                                 f"frames the map of {s.scene}/{s.seq} was built from")
            T_world_from_cam = seqmap.frames[s.image_index].T_world_from_cam
            if novel:
                view = self._novel_view(s, seqmap, T_world_from_cam, rng, fragment=not crop)
                if view is not None:
                    T_recorded_from_new, view = view
                    image, depth, T_world_from_cam = view.image, view.depth, view.T_world_from_cam
                    T_cam_from_cloud = invert_transform(T_recorded_from_new) @ T_cam_from_cloud
                    name += "+novel"
            if crop:
                cut = crop_map(seqmap.map_points, invert_transform(T_world_from_cam), s.K,
                               image.shape[:2], rng, self.cfg.crop, self.cfg.map_voxel_size)
                if cut is not None:
                    # the node's input: the crop in its prior's camera frame
                    prior = cut.T_cam_from_map_prior
                    points, fragment_frames = transform_points(prior, cut.points), None
                    colors = seqmap.map_colors[cut.indices]
                    T_cam_from_cloud = invert_transform(T_world_from_cam) @ invert_transform(prior)
                    name += "+map"
            if name != s.name:
                overlap = cloud_overlap(depth, s.K, T_cam_from_cloud, cKDTree(points))
        if self.cfg.photometric is not None:
            image = photometric_augment(image, rng, self.cfg.photometric)
        return PairSample(scene=s.scene, name=name, image=image, depth=depth, K=s.K,
                          points=points, T_cam_from_cloud=T_cam_from_cloud, overlap=overlap,
                          seq=s.seq, image_index=s.image_index, fragment_frames=fragment_frames,
                          colors=colors)

    def _novel_view(self, s: PairSample, seqmap: SequenceMap, T_world_from_cam: np.ndarray,
                    rng: np.random.Generator, fragment: bool
                    ) -> tuple[np.ndarray, RenderedView] | None:
        """(T_recorded_from_new, view) near the sample's camera, or None when no pose passed.
        With ``fragment``, the view must overlap the sample's fragment like a real pair."""
        accept = None
        if fragment:
            tree = cKDTree(s.points)

            def accept(check: RenderedView) -> bool:
                T_new_from_cloud = (invert_transform(check.T_world_from_cam) @ T_world_from_cam
                                    @ s.T_cam_from_cloud)
                return cloud_overlap(check.depth, check.K, T_new_from_cloud, tree,
                                     pixel_stride=1) >= self.cfg.min_overlap
        found = perturbed_view(seqmap.cloud, T_world_from_cam, s.K, s.image.shape[:2], rng,
                               self.cfg.perturb, self.cfg.render, accept)
        return None if found is None else (found.T_recorded_from_cam, found.view)
