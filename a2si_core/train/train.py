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

Modules: ``config`` (TrainConfig, the flags generated from it), ``augment``, ``distributed``,
``rng``, ``export``, ``targets`` and ``losses``; this one holds the ``Trainer`` and the command
line, and re-exports the names the tests and scripts import from here. Over 400 lines because
``Trainer`` (about 320: data, state and resume, the step, validation, the epoch loop) is one
object whose parts share its state; it is kept whole.
"""
from __future__ import annotations

import argparse
import copy
import json
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from a2si_core.checkpoint import load_checkpoint, save_checkpoint
from a2si_core.data.sources import ConcatPairs, open_frames, open_pairs
from a2si_core.model.a2si import A2SI, prepare_inputs
from a2si_core.model.agents import STAGE_REINFORCE, TriStageSchedule, reinforce_loss
from a2si_core.train.augment import augment_pair
from a2si_core.train.config import (RESUMABLE_CHANGES, AugmentConfig, TrainConfig,
                                    add_config_flags, config_from_args, loss_config, mix_config)
from a2si_core.train.distributed import DistInfo, all_true, init_distributed, parameter_checksum
from a2si_core.train.evaluate import evaluate_pairs
from a2si_core.train.export import export_checkpoint
from a2si_core.train.losses import total_loss
from a2si_core.train.rng import capture_rng, restore_rng, step_seed
from a2si_core.train.targets import build_targets, matching_losses

__all__ = ["TRAIN_STATE_FORMAT", "AugmentConfig", "DistInfo", "TrainConfig", "Trainer",
           "augment_pair", "build_parser", "config_from_args", "export_checkpoint",
           "init_distributed", "loss_config", "main", "mix_config", "parameter_checksum"]

log = logging.getLogger("a2si.train")

TRAIN_STATE_FORMAT = "a2si-train-state/1"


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
        if tcfg.init_skip and not tcfg.init:
            raise ValueError("--init-skip needs --init (the checkpoint the other weights come from)")
        if tcfg.init:
            # weights only: optimiser, lr schedule and the tri-stage epochs start afresh
            self._load_init(tcfg.init, tcfg.init_skip)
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

    def _load_init(self, path: str, skip: list[str]) -> None:
        """Start from ``path``'s weights. With ``skip`` (module prefixes) those modules keep a
        from-scratch start (a pretrained image encoder its published weights) and the config
        may differ from the checkpoint's only inside them; every other weight must match in
        name and shape, else a ValueError lists what does not."""
        if not skip:
            self.model.load_state_dict(load_checkpoint(path, self.cfg,
                                                       map_location=self.device).state_dict)
            return
        skipped = lambda k: any(k == p or k.startswith(p + ".") for p in skip)  # noqa: E731
        own = self.model.state_dict()
        if self.cfg.image.encoder != "resnet" and any(
                skipped(k) for k in own if k.startswith("image_backbone.")):
            self.model.image_backbone.load_pretrained_encoder()
            own = self.model.state_dict()
        stored = load_checkpoint(path, map_location=self.device).state_dict
        wrong = [k for k in own if not skipped(k)
                 and (k not in stored or stored[k].shape != own[k].shape)]
        wrong += [k for k in stored if not skipped(k) and k not in own]
        if wrong:
            raise ValueError(f"--init {path}: outside --init-skip {skip} these weights do not "
                             f"match the model in name or shape: {sorted(set(wrong))[:12]}"
                             f"{' ...' if len(set(wrong)) > 12 else ''}")
        unknown = [p for p in skip if not any(k == p or k.startswith(p + ".") for k in own)]
        if unknown:
            raise ValueError(f"--init-skip {unknown}: no module of the model has that prefix")
        kept = {k: v for k, v in stored.items() if not skipped(k)}
        self.model.load_state_dict({**own, **kept})
        log.info("init from %s: %d tensors loaded, %d kept from scratch (%s)", path, len(kept),
                 len(own) - len(kept), ", ".join(skip))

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
                   if v != self.tcfg.to_dict()[k] and k not in RESUMABLE_CHANGES]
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
        ok = all_true(bool(torch.isfinite(loss)), self.dist, self.device)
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


def build_parser() -> argparse.ArgumentParser:
    """``a2si-train``'s parser: ``--run-dir``, the TrainConfig flags (``add_config_flags``),
    then the flags of the invocation (device, threads, export...) that are not settings."""
    ap = argparse.ArgumentParser(prog="a2si-train", description=(
        "Train A2SI (presets paper/live, variants M1-M8). Re-run the same command to resume "
        "from RUN_DIR/last.pt. Multi-process: torchrun --nproc_per_node N -m "
        "a2si_core.train.train ..."))
    ap.add_argument("--run-dir", help="output folder (checkpoints, metrics.jsonl, tb/)")
    add_config_flags(ap)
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
