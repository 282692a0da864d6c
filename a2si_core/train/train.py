"""``a2si-train``: train A2SI (any preset / variant M1-M8) on real and synthetic pairs.

    a2si-train --run-dir runs/live-m8 --preset live --variant M8 \\
        --data 7scenes:../shared/data/7scenes/redkitchen --frames 0:450 --image-stride 5 \\
        [--data synthetic:DIR ...] [--val-data 7scenes:ROOT --val-frames 450:600] \\
        [--epochs 40 --iters-per-epoch 100 --checkpoint-every 50 --set point.max_points=4000]

Re-running the same command resumes from ``RUN_DIR/last.pt`` (model, optimiser, lr schedule,
RNG states, epoch and iteration), so an interrupted run continues exactly where it stopped.
Multi-GPU / multi-process: ``torchrun --nproc_per_node N -m a2si_core.train.train ...``
(NCCL on CUDA, gloo on CPU; each process takes every N-th sample).

One training step (batch size 1, as the baseline):
    sample (image, depth, K, cloud, T_cam_from_cloud) --augment (rotation about the cloud
    centre, translation, jitter, thinning)--> prepare_inputs --> A2SI.forward -> ModelOutputs
    targets from the GT depth + pose (``a2si_core.data.supervision``, outside forward):
        patch overlaps (image patches x superpoints), GT pixel-point pairs (fine map cells)
    L_t = coarse circle loss + fine circle loss; Stage II epochs add
    L_full = reinforce_loss(agents, L_t, alpha) (tri-stage variants only).

The tri-stage schedule (``TriStageSchedule``) is evaluated per epoch: stage, alpha and tau are
logged and the stage is set on the model before the epoch. Per-step randomness (sample order,
augmentation, Bernoulli actions, fine-pair sampling) is drawn from generators seeded by
(seed, epoch, iteration, rank), which is what makes resume bit-exact on the same device.

``a2si-train --export CKPT --out FILE [--half]`` writes a deployable checkpoint (weights +
config + data/metrics metadata, training state stripped).
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import logging
import math
import os
import random
import sys
import time
import typing
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from a2si_core.checkpoint import load_checkpoint, save_checkpoint
from a2si_core.config import (PRESETS, ModelConfig, apply_inference_overrides, apply_overrides,
                              make_config, parse_value, split_key_value)
from a2si_core.data.sources import ConcatPairs, open_frames, open_pairs
from a2si_core.geometry import invert_transform, make_transform, transform_points
from a2si_core.model.a2si import A2SI, prepare_inputs
from a2si_core.model.agents import STAGE_REINFORCE, TriStageSchedule, reinforce_loss
from a2si_core.train.evaluate import evaluate_pairs
from a2si_core.train.losses import LossConfig, total_loss
from a2si_core.train.targets import build_targets, matching_losses

log = logging.getLogger("a2si.train")

TRAIN_STATE_FORMAT = "a2si-train-state/1"


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------

@dataclass
class AugmentConfig:
    """Geometric augmentation of a training pair (``augment_pair``): the cloud is moved and
    thinned, the ground truth follows."""
    enabled: bool = True
    max_rotation_deg: float = 10.4            # about a random axis through the cloud centre
    translation_std: float = 0.1 / math.sqrt(3.0)  # metres per axis
    jitter: float = 0.0025                    # metres, uniform +-
    max_points: int = 30000                   # random thinning of the input cloud


@dataclass
class TrainConfig:
    """Everything a training run depends on (stored in its checkpoints; a resume must match it
    except for ``_RESUMABLE_CHANGES``); ``a2si-train``'s flags are generated from its fields."""
    preset: str = "live"
    variant: str = "M8"
    overrides: list[str] = field(default_factory=list)   # "section.key=value" on the preset
    epochs: int = 20
    iters_per_epoch: int = 0                  # 0 = one pass over the training pairs
    lr: float = 1e-4
    weight_decay: float = 1e-6
    lr_decay: float = 0.95                    # multiplied into lr after every epoch
    grad_clip: float = 0.0                    # max grad norm, 0 = off (the baseline: off)
    seed: int = 0
    checkpoint_every: int = 0                 # also save last.pt every N iterations (0 = epochs only)
    keep_epoch_checkpoints: bool = True       # epoch_NNN.pt next to last.pt
    supervision_pixel_stride: int = 2         # pixels (network input) used for patch overlaps
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: list[str] = field(default_factory=list)         # "dataset:root" or manifest paths
    split: str = "all"
    frames: str | None = None                 # "START:END" for the real data (END exclusive)
    image_stride: int = 25
    val_data: list[str] = field(default_factory=list)
    val_split: str = "all"
    val_frames: str | None = None
    val_image_stride: int = 25
    val_every: int = 0                        # epochs between validations (0 = never)
    val_max_pairs: int = 0                    # 0 = all validation pairs
    init: str | None = None                   # checkpoint whose weights start the run (fine-tune)
    novel_views: float = 0.0                  # share of samples whose image is a novel view
    map_crops: float = 0.0                    # share of samples whose cloud is a training-map crop
    photometric: bool = False                 # photometric augmentation of the training images

    def to_dict(self) -> dict:
        """Plain nested dict (the checkpoint's ``train_config``)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        """The inverse of ``to_dict``; unknown keys are a ValueError naming them."""
        d = dict(d)
        aug = AugmentConfig(**d.pop("augment", {}))
        loss = LossConfig(**d.pop("loss", {}))
        known = {f.name for f in dataclasses.fields(cls)}
        extra = set(d) - known
        if extra:
            raise ValueError(f"unknown training config key(s): {sorted(extra)}")
        return cls(augment=aug, loss=loss, **d)

    def model_config(self) -> ModelConfig:
        """The model config: the preset and variant with ``overrides`` applied."""
        return apply_overrides(make_config(self.preset, self.variant), self.overrides)


# Fields that may change between the runs of one run folder without breaking its resume.
_RESUMABLE_CHANGES = {"epochs", "checkpoint_every", "val_every", "val_max_pairs",
                      "keep_epoch_checkpoints"}


# --------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------

def mix_config(tcfg: TrainConfig):
    """The MixConfig of --novel-views / --map-crops / --photometric, or None when all are off
    (the pairs are then used as they are)."""
    from a2si_core.data.photometric import PhotometricConfig
    from a2si_core.data.training_mix import MixConfig

    if not (tcfg.novel_views or tcfg.map_crops or tcfg.photometric):
        return None
    return MixConfig(novel_views=tcfg.novel_views, map_crops=tcfg.map_crops,
                     photometric=PhotometricConfig() if tcfg.photometric else None)


def augment_pair(points: np.ndarray, T_cam_from_cloud: np.ndarray, rng: np.random.Generator,
                 cfg: AugmentConfig, colors: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The baseline's cloud augmentation; returns (points', T_cam_from_cloud', colors')
    consistent.

    points' = R (p - c) + c + t (+ jitter), c the cloud centre, R a rotation by at most
    ``max_rotation_deg`` about a random axis, t ~ N(0, translation_std^2) per axis; the GT
    becomes ``T_cam_from_cloud @ inv(A)`` with A that rigid motion. At most ``max_points``
    points are kept at random, first; ``colors`` ((N,3) per point, or None) keep the same
    rows. The random draws do not depend on ``colors``.
    """
    points = np.asarray(points, dtype=np.float32)
    if len(points) > cfg.max_points:
        keep = np.sort(rng.choice(len(points), cfg.max_points, replace=False))
        points = points[keep]
        if colors is not None:
            colors = colors[keep]
    if not cfg.enabled:
        return points, T_cam_from_cloud, colors
    axis = rng.normal(size=3)
    axis /= max(np.linalg.norm(axis), 1e-12)
    angle = np.radians(rng.uniform(0.0, cfg.max_rotation_deg))
    R, _ = cv2.Rodrigues(axis * angle)
    c = points.astype(np.float64).mean(axis=0)
    t = rng.normal(0.0, cfg.translation_std, size=3)
    A = make_transform(R, c - R @ c + t)
    out = transform_points(A, points.astype(np.float64))
    out += rng.uniform(-cfg.jitter, cfg.jitter, size=out.shape)
    return out.astype(np.float32), T_cam_from_cloud @ invert_transform(A), colors


# --------------------------------------------------------------------------------------------
# Distributed helpers
# --------------------------------------------------------------------------------------------

@dataclass
class DistInfo:
    """This process's place in a (torchrun) process group; the defaults are a single process."""
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        """Whether there are several processes."""
        return self.world_size > 1

    @property
    def main(self) -> bool:
        """Whether this is rank 0, the process that logs, validates and writes."""
        return self.rank == 0


def init_distributed(device: str) -> DistInfo:
    """torchrun's environment -> process group (NCCL for CUDA, gloo for CPU); single process
    otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def _all_true(flag: bool, info: DistInfo, device: torch.device) -> bool:
    """True when ``flag`` holds on every process (NCCL needs the tensor on the GPU)."""
    if not info.enabled:
        return flag
    t = torch.tensor([1.0 if flag else 0.0], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MIN)
    return bool(t.item() > 0.5)


def parameter_checksum(model: torch.nn.Module) -> float:
    """Sum of every parameter (float64): equal on every rank when the replicas agree."""
    return float(sum(p.detach().double().sum().item() for p in model.parameters()))


# --------------------------------------------------------------------------------------------
# RNG
# --------------------------------------------------------------------------------------------

def step_seed(seed: int, epoch: int, iteration: int, rank: int) -> int:
    """The seed of one training step's generators, from (seed, epoch, iteration, rank) alone,
    so a resumed run draws what the uninterrupted one would."""
    return int(np.random.SeedSequence([seed, epoch, iteration, rank]).generate_state(1)[0])


def capture_rng() -> dict:
    """Global RNG states as plain containers (weights_only-loadable)."""
    np_state = np.random.get_state()
    state = {"torch": torch.get_rng_state(), "python": random.getstate(),
             "numpy": {"name": np_state[0], "keys": torch.from_numpy(np_state[1].astype(np.int64)),
                       "pos": int(np_state[2]), "has_gauss": int(np_state[3]),
                       "cached": float(np_state[4])}}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict) -> None:
    """Set the global RNGs back to a ``capture_rng`` state."""
    torch.set_rng_state(state["torch"])
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"],
                         n["has_gauss"], n["cached"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# --------------------------------------------------------------------------------------------
# The trainer
# --------------------------------------------------------------------------------------------

class Trainer:
    """One run folder: config, checkpoints (last.pt, epoch_NNN.pt, best.pt), metrics.jsonl,
    TensorBoard events (tb/)."""

    def __init__(self, tcfg: TrainConfig, run_dir: str | Path, device: str = "cpu",
                 progress: bool = True, dist_info: DistInfo | None = None,
                 train_data=None, val_data=None):
        self.tcfg = tcfg
        self.run_dir = Path(run_dir)
        self.dist = dist_info or DistInfo()
        self.device = torch.device(device)
        self.progress = progress and self.dist.main
        self.cfg = tcfg.model_config()
        if tcfg.iters_per_epoch < 0 or tcfg.epochs < 1:
            raise ValueError("epochs must be >= 1 and iters_per_epoch >= 0")
        torch.manual_seed(tcfg.seed)
        self.model = A2SI(self.cfg).to(self.device)
        if tcfg.init:
            # weights only: optimiser, lr schedule and the tri-stage epochs start afresh
            self.model.load_state_dict(load_checkpoint(tcfg.init, self.cfg,
                                                       map_location=self.device).state_dict)
        elif self.cfg.image.encoder != "resnet":
            # from scratch, but the image encoder starts from its published weights (a resume
            # overwrites them with the run's own in try_resume)
            self.model.image_backbone.load_pretrained_encoder()
        # A frozen encoder's parameters have requires_grad off: Adam never touches them.
        self.optimizer = torch.optim.Adam([p for p in self.model.parameters() if p.requires_grad],
                                          lr=tcfg.lr,
                                          weight_decay=tcfg.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.ExponentialLR(self.optimizer, tcfg.lr_decay)
        self.schedule = TriStageSchedule(self.cfg.agents)
        self.ddp = None
        if self.dist.enabled:
            # find_unused_parameters: Stage I and II use different parts of the agent module
            self.ddp = torch.nn.parallel.DistributedDataParallel(
                self.model, find_unused_parameters=True)
        self.epoch = 0
        self.iteration = 0          # within the epoch, next to run
        self.global_step = 0
        self.best: dict | None = None
        self.train_seconds = 0.0
        self.train_data = train_data
        self.val_data = val_data
        self.writer = None

    # -- data ---------------------------------------------------------------------------------

    def open_data(self) -> None:
        """Open the training pairs (with the training mix when configured) and the validation
        pairs, unless given to the constructor; no training pair is a ValueError."""
        cache = self.run_dir.parent / "prepared"
        if self.train_data is None:
            if not self.tcfg.data:
                raise ValueError("no training data: give --data at least once")
            parts = [open_pairs(s, self.tcfg.split, self.tcfg.frames, self.tcfg.image_stride,
                                cache, self.progress) for s in self.tcfg.data]
            mix = mix_config(self.tcfg)
            if mix is not None:
                from a2si_core.data.training_mix import SceneMaps, TrainingMix

                # one mix per source, each with its own maps and random stream
                parts = [TrainingMix(part, SceneMaps(*open_frames(spec, self.tcfg.split,
                                                                  self.tcfg.frames),
                                                     mix, cache, self.progress),
                                     mix, seed=self.tcfg.seed, stream=k)
                         for k, (spec, part) in enumerate(zip(self.tcfg.data, parts))]
            self.train_data = ConcatPairs(parts)
        if len(self.train_data) == 0:
            raise ValueError("the training data has no pairs (check --data, --split, --frames)")
        if self.val_data is None and self.tcfg.val_data:
            self.val_data = ConcatPairs([open_pairs(s, self.tcfg.val_split, self.tcfg.val_frames,
                                                    self.tcfg.val_image_stride, cache,
                                                    self.progress)
                                         for s in self.tcfg.val_data])

    def iters_in_epoch(self) -> int:
        """Iterations per epoch of this process (``iters_per_epoch``, 0 = one pass)."""
        per_rank = math.ceil(len(self.train_data) / self.dist.world_size)
        return self.tcfg.iters_per_epoch or per_rank

    def sample_order(self, epoch: int) -> np.ndarray:
        """This rank's sample indices for ``epoch``: seeded permutations, repeated as needed.
        Data that draws per-epoch samples (novel views, map crops) is moved to ``epoch``."""
        if hasattr(self.train_data, "set_epoch"):
            self.train_data.set_epoch(epoch)
        n, need = len(self.train_data), self.iters_in_epoch() * self.dist.world_size
        order, k = [], 0
        while sum(len(o) for o in order) < need:
            order.append(np.random.default_rng([self.tcfg.seed, epoch, k]).permutation(n))
            k += 1
        return np.concatenate(order)[:need][self.dist.rank::self.dist.world_size]

    # -- state --------------------------------------------------------------------------------

    def state(self) -> dict:
        """The training state a resume needs (optimiser, schedule, counters, RNGs, best)."""
        return {"format": TRAIN_STATE_FORMAT, "train_config": self.tcfg.to_dict(),
                "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                "epoch": self.epoch, "iteration": self.iteration, "global_step": self.global_step,
                "rng": capture_rng(), "best": self.best, "train_seconds": self.train_seconds,
                "world_size": self.dist.world_size}

    def save(self, name: str) -> Path:
        """Write ``run_dir/name``: weights, config, data description and training state."""
        meta = {"epoch": self.epoch, "iteration": self.iteration, "global_step": self.global_step,
                "variant": self.cfg.variant, "preset": self.cfg.preset,
                "data": {"train": self.tcfg.data, "frames": self.tcfg.frames,
                         "split": self.tcfg.split, "image_stride": self.tcfg.image_stride},
                "train_state": self.state()}
        return save_checkpoint(self.run_dir / name, self.model, self.cfg, meta)

    def try_resume(self) -> bool:
        """Resume from ``run_dir/last.pt`` if there is one (False otherwise); a run started
        with other settings is a ValueError naming them."""
        path = self.run_dir / "last.pt"
        if not path.is_file():
            return False
        ckpt = load_checkpoint(path, self.cfg, map_location=self.device)
        st = ckpt.metadata.get("train_state")
        if not st or st.get("format") != TRAIN_STATE_FORMAT:
            raise ValueError(f"{path} holds no training state; start a new --run-dir")
        old = TrainConfig.from_dict(st["train_config"])
        changed = [k for k, v in old.to_dict().items()
                   if v != self.tcfg.to_dict()[k] and k not in _RESUMABLE_CHANGES]
        if changed:
            raise ValueError(f"{self.run_dir} was started with other settings ({', '.join(changed)}"
                             f"); resume it with the same arguments or use a new --run-dir")
        if st["world_size"] != self.dist.world_size:
            log.warning("resuming a %d-process run with %d processes: the sample order changes",
                        st["world_size"], self.dist.world_size)
        self.model.load_state_dict(ckpt.state_dict)
        self.optimizer.load_state_dict(st["optimizer"])
        self.scheduler.load_state_dict(st["scheduler"])
        self.epoch, self.iteration = st["epoch"], st["iteration"]
        self.global_step, self.best = st["global_step"], st["best"]
        self.train_seconds = st.get("train_seconds", 0.0)
        restore_rng(st["rng"])
        if self.dist.main:
            log.info("resumed %s at epoch %d, iteration %d (step %d)", path, self.epoch,
                     self.iteration, self.global_step)
        return True

    # -- one step -----------------------------------------------------------------------------

    def train_step(self, sample, epoch: int, iteration: int) -> dict:
        """One optimiser step on one pair (skipped on every rank when a loss is not finite):
        the loss terms and step statistics, as logged."""
        info = self.schedule(epoch)
        seed = step_seed(self.tcfg.seed, epoch, iteration, self.dist.rank)
        rng = np.random.default_rng(seed)
        torch.manual_seed(seed)
        gen = torch.Generator().manual_seed(seed)
        points, T, colors = augment_pair(sample.points, sample.T_cam_from_cloud, rng,
                                         self.tcfg.augment, sample.colors)
        inputs = prepare_inputs(sample.image, sample.K, points, self.cfg, colors).to(self.device)
        net = self.ddp if self.ddp is not None else self.model
        outputs = net(inputs)
        targets = build_targets(outputs, sample.depth, inputs.K, T, self.cfg, self.tcfg.loss,
                                self.tcfg.supervision_pixel_stride)
        coarse, fine, n_fine = matching_losses(outputs, targets, self.tcfg.loss, gen)
        task = self.tcfg.loss.weight_coarse * coarse + self.tcfg.loss.weight_fine * fine
        full = None
        if outputs.agents is not None and info.stage == STAGE_REINFORCE:
            full = reinforce_loss(outputs.agents, task, info.alpha, self.cfg.agents)
        terms = total_loss(coarse, fine, full, self.tcfg.loss)
        loss = terms["loss"]
        ok = _all_true(bool(torch.isfinite(loss)), self.dist, self.device)
        self.optimizer.zero_grad(set_to_none=True)
        if ok:
            loss.backward()
            if self.tcfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.tcfg.grad_clip)
            self.optimizer.step()
        out = {k: float(v.detach()) for k, v in terms.items()}
        out.update(stage=info.stage, alpha=info.alpha, tau=info.tau, gt_pairs=n_fine,
                   positives=int((targets.overlaps > self.tcfg.loss.coarse_pos_overlap).sum()),
                   skipped=not ok, lr=self.optimizer.param_groups[0]["lr"])
        if outputs.agents is not None:
            out["agents_selected"] = float(outputs.agents.actions.sum())
        return out

    # -- validation ---------------------------------------------------------------------------

    def validate(self) -> dict:
        """Registration metrics of the current weights on the validation pairs (rank 0)."""
        model = copy.deepcopy(self.model)
        res = evaluate_pairs(model, self.cfg, self.val_data, device=self.device,
                             max_pairs=self.tcfg.val_max_pairs, progress=False)
        return res["mean"]

    def _validate_and_keep_best(self) -> dict | None:
        """Validate after an epoch; the best (RR, then IR) epoch becomes best.pt.

        A failing validation is logged and skipped: it must not end a long run.
        """
        try:
            val = self.validate()
        except Exception:  # noqa: BLE001 - any evaluation failure; training goes on
            log.exception("validation after epoch %d failed; training continues", self.epoch - 1)
            return None
        self._log({"kind": "val", "epoch": self.epoch - 1, "step": self.global_step,
                   **{k: v for k, v in val.items() if isinstance(v, (int, float))}})
        key = (val["RR"], val["IR"])
        if self.best is None or key > (self.best["RR"], self.best["IR"]):
            self.best = {"epoch": self.epoch - 1, "step": self.global_step,
                         **{k: val[k] for k in ("IR", "FMR", "RR", "PIR", "RRE", "RTE")}}
            self.save("best.pt")
        # last.pt again, so that a resume knows the best epoch so far
        self.save("last.pt")
        return val

    # -- loop ---------------------------------------------------------------------------------

    def _log(self, record: dict) -> None:
        if not self.dist.main:
            return
        with open(self.run_dir / "metrics.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")
        if self.writer is not None:
            for k, v in record.items():
                if isinstance(v, (int, float)) and not isinstance(v, bool) and k not in (
                        "epoch", "iteration", "step"):
                    self.writer.add_scalar(f"{record.get('kind', 'train')}/{k}", v,
                                           record["step"])

    def run(self, stop_after: int | None = None) -> dict:
        """Train until ``epochs`` (or ``stop_after`` more steps: an interruption for tests).

        Returns {"epoch", "global_step", "seconds", "last_loss"}.
        """
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.open_data()
        self.try_resume()
        if self.dist.main:
            (self.run_dir / "train_config.json").write_text(json.dumps(self.tcfg.to_dict(), indent=1))
            try:
                from torch.utils.tensorboard import SummaryWriter
                self.writer = SummaryWriter(str(self.run_dir / "tb"))
            except ImportError:
                log.warning("tensorboard is not installed: no TensorBoard curves")
            log.info("training %s/%s: %d pairs, %d iterations per epoch, %d epochs, %d process(es)",
                     self.cfg.preset, self.cfg.variant, len(self.train_data), self.iters_in_epoch(),
                     self.tcfg.epochs, self.dist.world_size)
        done, last = 0, math.nan
        self.model.train()
        while self.epoch < self.tcfg.epochs:
            info = self.schedule(self.epoch)
            self.model.set_agent_stage(info.stage)
            order = self.sample_order(self.epoch)
            n_iter = len(order)
            bar = tqdm(total=n_iter, initial=self.iteration, desc=f"epoch {self.epoch} "
                       f"(stage {info.stage})", disable=not self.progress, mininterval=5.0,
                       dynamic_ncols=True)
            sums: dict[str, float] = {}
            while self.iteration < n_iter:
                if stop_after is not None and done >= stop_after:
                    bar.close()
                    return self._finish(last, interrupted=True)
                t0 = time.perf_counter()
                sample = self.train_data[int(order[self.iteration])]
                rec = self.train_step(sample, self.epoch, self.iteration)
                dt = time.perf_counter() - t0
                self.train_seconds += dt
                last = rec["loss"]
                self.iteration += 1
                self.global_step += 1
                done += 1
                rec.update(kind="train", epoch=self.epoch, iteration=self.iteration - 1,
                           step=self.global_step, seconds=dt, pair=sample.name)
                self._log(rec)
                for k in ("loss", "coarse", "fine", "full"):
                    if k in rec:
                        sums[k] = sums.get(k, 0.0) + rec[k]
                sums["n"] = sums.get("n", 0) + 1
                bar.set_postfix(loss=f"{rec['loss']:.3f}", c=f"{rec['coarse']:.3f}",
                                f=f"{rec['fine']:.3f}", s=f"{dt:.2f}")
                bar.update(1)
                if (self.tcfg.checkpoint_every and self.global_step % self.tcfg.checkpoint_every == 0
                        and self.dist.main and self.iteration < n_iter):
                    self.save("last.pt")
            bar.close()
            self.epoch += 1
            self.iteration = 0
            self.scheduler.step()
            summary = {k: v / sums["n"] for k, v in sums.items() if k != "n"} if sums else {}
            val = None
            if self.dist.main:
                self.save("last.pt")
                if self.tcfg.keep_epoch_checkpoints:
                    self.save(f"epoch_{self.epoch - 1:03d}.pt")
            if (self.val_data is not None and len(self.val_data) and self.tcfg.val_every
                    and self.epoch % self.tcfg.val_every == 0 and self.dist.main):
                val = self._validate_and_keep_best()
                msg = " ".join(f"{k} {v:.4f}" for k, v in summary.items())
                if val is not None:
                    msg += (f" | val RR {100 * val['RR']:.1f} IR {100 * val['IR']:.1f} "
                            f"FMR {100 * val['FMR']:.1f}")
                log.info("epoch %d done (stage %d, step %d, %.0f s trained): %s", self.epoch - 1,
                         info.stage, self.global_step, self.train_seconds, msg)
        return self._finish(last, interrupted=False)

    def _finish(self, last: float, interrupted: bool) -> dict:
        if self.dist.enabled:
            sums = torch.tensor([parameter_checksum(self.model)], dtype=torch.float64,
                                device=self.device)
            lo, hi = sums.clone(), sums.clone()
            dist.all_reduce(lo, op=dist.ReduceOp.MIN)
            dist.all_reduce(hi, op=dist.ReduceOp.MAX)
            if self.dist.main:
                log.info("ddp: %d processes, parameter checksum spread %.3g", self.dist.world_size,
                         float(hi - lo))
        if interrupted and self.dist.main:
            self.save("last.pt")
        if self.writer is not None:
            self.writer.flush()
        return {"epoch": self.epoch, "global_step": self.global_step, "seconds": self.train_seconds,
                "last_loss": last}


# --------------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------------

def export_checkpoint(src: str | Path, dst: str | Path, half: bool = True,
                      metadata: dict | None = None, overrides: list[str] = ()) -> Path:
    """A training checkpoint -> a deployable one (weights + config + data/metrics metadata);
    ``overrides`` may change its matching and PnP settings (the deployed defaults)."""
    ckpt = load_checkpoint(src)
    cfg = apply_inference_overrides(ckpt.config, list(overrides))
    model = A2SI(ckpt.config)
    model.load_state_dict(ckpt.state_dict)
    meta = {k: v for k, v in ckpt.metadata.items()
            if k not in ("train_state", "version", "created", "dtype")}
    st = ckpt.metadata.get("train_state") or {}
    if st:
        meta["training"] = {"train_config": st.get("train_config"), "best": st.get("best"),
                            "train_seconds": st.get("train_seconds"),
                            "world_size": st.get("world_size")}
    meta["source"] = str(src)
    if overrides:
        meta["inference_overrides"] = list(overrides)
    meta.update(metadata or {})
    return save_checkpoint(dst, model, cfg, meta, half=half)


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------

# a2si-train's flags for the TrainConfig fields, in --help order. Each flag takes its type and
# default from the field and its name from the field's (dashes for underscores) unless "flag"
# says otherwise; the rest are argparse's keywords. A bool field defaulting to True is a --no-...
# flag; a list field is repeatable; "augment.max_points" is a field of TrainConfig.augment;
# "loss" collects LossConfig KEY=VALUE settings (``loss_config``). Fields with no entry here
# (augment's rotation, translation and jitter) have no flag.
_SPLITS = ["train", "val", "test", "all"]
_FIELD_FLAGS: dict[str, dict] = {
    "preset": dict(choices=sorted(PRESETS)),
    "variant": dict(choices=[f"M{i}" for i in range(1, 9)]),
    "overrides": dict(flag="--set", metavar="KEY=VALUE",
                      help="model config override, e.g. point.max_points=4000 (repeatable); with "
                           "--export: matching.* and pnp.* only, the deployed defaults"),
    "loss": dict(metavar="KEY=VALUE", help="loss setting (a LossConfig field), e.g. "
                 "fine_neg_radius_3d=0.05 (repeatable)"),
    "data": dict(metavar="SPEC",
                 help="7scenes:ROOT, rgbdv2:ROOT, synthetic:DIR or a manifest (repeatable)"),
    "split": dict(choices=_SPLITS),
    "frames": dict(metavar="START:END[,...]",
                   help="frame range(s) of the data, END exclusive (e.g. 0:450; 0:275,475:600 "
                        "for the far-view split)"),
    "image_stride": {},
    "val_data": dict(metavar="SPEC"),
    "val_split": dict(choices=_SPLITS),
    "val_frames": dict(metavar="START:END"),
    "val_image_stride": {},
    "val_every": dict(help="epochs (0 = never)"),
    "val_max_pairs": {},
    "epochs": {},
    "iters_per_epoch": dict(help="iterations per epoch and process (0 = one pass over the pairs)"),
    "lr": {},
    "weight_decay": {},
    "lr_decay": dict(help="per epoch"),
    "grad_clip": {},
    "seed": {},
    "checkpoint_every": dict(help="also save last.pt every N iterations"),
    "keep_epoch_checkpoints": dict(flag="--no-epoch-checkpoints"),
    "augment.enabled": dict(flag="--no-augment"),
    "augment.max_points": dict(flag="--max-points", help="random thinning of the training clouds"),
    "novel_views": dict(metavar="FRACTION",
                        help="share of training samples whose image is rendered from the fused "
                             "training map at a pose near the recorded one (0 = off)"),
    "map_crops": dict(metavar="FRACTION",
                      help="share of training samples whose cloud is a frustum crop of the fused "
                           "training map, the node's map-mode input (0 = off)"),
    "photometric": dict(help="photometric augmentation of the training images (brightness, "
                             "contrast, gamma, colour, blur, noise)"),
    "supervision_pixel_stride": dict(flag="--supervision-stride",
                                     help="pixel stride of the GT patch overlaps (network input "
                                          "pixels)"),
    "init": dict(metavar="CKPT",
                 help="start from CKPT's weights (same preset/variant architecture), e.g. to "
                      "fine-tune on corrected data; optimiser and schedule start afresh"),
}


def _field_type_and_default(path: str):
    """The type hint and default value of the TrainConfig field ``path`` ("a" or "a.b")."""
    owner = TrainConfig()
    *sections, name = path.split(".")
    for section in sections:
        owner = getattr(owner, section)
    return typing.get_type_hints(type(owner))[name], getattr(owner, name)


def _add_field_flag(ap: argparse.ArgumentParser, path: str, options: dict) -> None:
    """One flag of ``_FIELD_FLAGS``; its value lands in ``args.<path with _ for .>``."""
    kw = dict(options)
    flag = kw.pop("flag", "--" + path.rsplit(".", 1)[-1].replace("_", "-"))
    kw["dest"] = path.replace(".", "_")
    hint, default = _field_type_and_default(path)
    if hint is bool:
        kw["action"] = "store_false" if default else "store_true"
    else:
        if "choices" not in kw:   # the metavar argparse derives from the flag, not ``dest``
            kw.setdefault("metavar", flag.lstrip("-").replace("-", "_").upper())
        if path == "loss" or typing.get_origin(hint) is list:
            kw.update(action="append", default=[])
        else:
            scalar = next((a for a in typing.get_args(hint) if a is not type(None)), hint)
            kw.update(type=scalar, default=default)
    ap.add_argument(flag, **kw)


def build_parser() -> argparse.ArgumentParser:
    """``a2si-train``'s parser: ``--run-dir``, one flag per ``_FIELD_FLAGS`` entry, then the
    flags of the invocation (device, threads, export...) that are not training settings."""
    ap = argparse.ArgumentParser(prog="a2si-train", description=(
        "Train A2SI (presets paper/live, variants M1-M8). Re-run the same command to resume "
        "from RUN_DIR/last.pt. Multi-process: torchrun --nproc_per_node N -m "
        "a2si_core.train.train ..."))
    ap.add_argument("--run-dir", help="output folder (checkpoints, metrics.jsonl, tb/)")
    for path, options in _FIELD_FLAGS.items():
        _add_field_flag(ap, path, options)
    ap.add_argument("--stop-after", type=int, default=None,
                    help="stop after N iterations of this invocation (saving last.pt)")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = default)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    ap.add_argument("--export", metavar="CKPT", help="export CKPT to --out and exit")
    ap.add_argument("--out", help="with --export: destination file")
    ap.add_argument("--full-precision", action="store_true",
                    help="with --export: keep float32 (default float16 storage)")
    ap.add_argument("--metrics-json", help="with --export: a2si-eval JSON whose 'mean' is stored")
    return ap


def loss_config(overrides: list[str]) -> LossConfig:
    """The default LossConfig with ``KEY=VALUE`` overrides; unknown keys and values that do not
    parse as the field's type are a ValueError naming them."""
    values = dataclasses.asdict(LossConfig())
    for item in overrides:
        key, text = split_key_value(item, "--loss")
        if key not in values:
            raise ValueError(f"--loss '{item}': unknown loss setting '{key}', expected one of "
                             f"{', '.join(sorted(values))}")
        try:
            values[key] = parse_value(text, values[key])
        except ValueError:
            raise ValueError(f"--loss '{item}': expected {type(values[key]).__name__}, "
                             f"got '{text}'") from None
    return LossConfig(**values)


def config_from_args(args) -> TrainConfig:
    """The TrainConfig of ``build_parser`` arguments: each ``_FIELD_FLAGS`` flag into its field
    (``augment.*`` into an AugmentConfig, ``loss`` through ``loss_config``)."""
    values = {path: getattr(args, path.replace(".", "_")) for path in _FIELD_FLAGS}
    values = {k: list(v) if isinstance(v, list) else v for k, v in values.items()}
    augment = {k.split(".", 1)[1]: values.pop(k) for k in list(values) if k.startswith("augment.")}
    values["loss"] = loss_config(values["loss"])
    return TrainConfig(augment=AugmentConfig(**augment), **values)


def main(argv=None) -> int:
    """``a2si-train``: train (or resume) a run, or ``--export`` a checkpoint; 2 on bad input."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S")
    try:
        if args.export:
            if not args.out:
                raise ValueError("--export needs --out FILE")
            extra = {}
            if args.metrics_json:
                extra["metrics"] = json.loads(Path(args.metrics_json).read_text())["mean"]
            path = export_checkpoint(args.export, args.out, half=not args.full_precision,
                                     metadata=extra, overrides=args.overrides)
            print(f"exported {args.export} -> {path} ({path.stat().st_size / 1e6:.1f} MB)")
            return 0
        if not args.run_dir:
            raise ValueError("--run-dir is required for training")
        if args.threads:
            torch.set_num_threads(args.threads)
        tcfg = config_from_args(args)
        mix_config(tcfg)                # bad --novel-views / --map-crops fail before any work
        info = init_distributed(args.device)
        device = args.device
        if device.startswith("cuda") and info.enabled:
            device = f"cuda:{info.local_rank}"
            torch.cuda.set_device(device)
        trainer = Trainer(tcfg, args.run_dir, device=device, progress=not args.quiet,
                          dist_info=info)
        result = trainer.run(stop_after=args.stop_after)
        if info.main:
            print(json.dumps(result))
        if info.enabled:
            dist.barrier()
            dist.destroy_process_group()
        return 0
    except (ValueError, FileNotFoundError) as exc:
        print(f"a2si-train: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
