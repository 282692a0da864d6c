"""``a2si-eval``: registration metrics of a checkpoint over a dataset, in the paper's Table 1 layout.

    a2si-eval --dataset 7scenes|rgbdv2|synthetic --root DIR [--split train|val|test|all]
              [--frames START:END] [--image-stride N] [--checkpoint PATH] [--variant V]
              --json OUT.json [--out-dir DIR] [--max-pairs N] [--pictures 4]
              [--train-data SPEC ... [--train-frames START:END[,...]]]

Every pair goes through ``Registrar.register`` (image, K, cloud and the cloud's colours where
it has them, unless ``--no-colors``; no depth, no GT). The GT
depth and pose are used afterwards, for the metrics of ``a2si_core.metrics``: IR, FMR, RR, PIR,
RRE, RTE (and the ORR diagnostic) per pair, per scene and their mean. PIR needs the coarse
patch pairs, which the registration result does not carry: they are recomputed from the
forward pass's outputs (captured with a forward hook) with the model's own
``coarse_matching``.

How far the evaluation is from training (``a2si_core.view_distance``): RR and IR per
image-fragment gap bucket, always; with ``--train-data`` (the training run's --data specs and
``--train-frames`` its --frames), each image's view distance to the training cameras (GT
poses of both, read from the raw roots: this is evaluation, the model never sees them), their
histogram and RR and IR per distance bucket.

Outputs: the tables on stdout; ``--json`` with {"mean", "scenes", "pairs", "generalisation",
"checkpoint", "config", "dataset"}; with ``--out-dir``: ``corr_<k>.png`` correspondence
pictures of a few pairs (image left, the cloud seen from the GT camera right, green lines =
matches within the IR threshold, red = wrong), ``rmse.png`` (per-pair RMSE, log scale, RR
threshold marked) and ``generalisation.png`` (the view-distance histogram, RR and IR per
distance and per gap bucket); the drawing is in ``a2si_core.train.eval_plots``.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from a2si_core.config import PRESETS, ModelConfig, apply_inference_overrides, make_config
from a2si_core.data.sources import open_pairs, parse_frames, raw_source
from a2si_core.metrics import aggregate, evaluate_pair, format_table1, json_safe
from a2si_core.model.matching import coarse_matching
from a2si_core.registrar import DEFAULT_CHECKPOINT, Registrar
from a2si_core.train.eval_plots import (save_correspondence_picture,
                                        save_generalisation_plot, save_rmse_plot)
from a2si_core.train.targets import network_depth, patch_overlap_matrix
from a2si_core.view_distance import (DEFAULT_MAX_ANGLE_DEG, Cameras, bucket_report,
                                     format_report, fragment_gap, read_cameras)

log = logging.getLogger("a2si.eval")


class _Capture:
    """Keeps the last forward pass's inputs and outputs of a model (hooks, removable)."""

    def __init__(self, model: torch.nn.Module):
        self.inputs = None
        self.outputs = None
        self._handles = [model.register_forward_pre_hook(self._pre),
                         model.register_forward_hook(self._post)]

    def _pre(self, module, args):
        self.inputs = args[0]

    def _post(self, module, args, output):
        self.outputs = output

    def close(self) -> None:
        """Remove the hooks."""
        for h in self._handles:
            h.remove()


def evaluate_pairs(model_or_registrar, cfg: ModelConfig | None, dataset, device="cpu",
                   max_pairs: int = 0, progress: bool = True, pictures: int = 0,
                   out_dir: str | Path | None = None, pir_pixel_stride: int = 2,
                   colors: bool = True) -> dict:
    """Register every pair of ``dataset`` and aggregate the metrics.

    Args:
        model_or_registrar: a Registrar, or an A2SI module (wrapped with ``cfg``).
        dataset: indexable of PairSample (PairDataset, ConcatPairs).
        max_pairs: evaluate at most this many pairs, evenly spread (0 = all).
        pictures: correspondence pictures to save into ``out_dir`` (evenly spread pairs).
        pir_pixel_stride: pixel stride of the GT patch overlaps behind PIR.
        colors: pass the clouds' colours (where they have them); False evaluates a colour
            model on colourless clouds.

    Returns:
        ``a2si_core.metrics.aggregate`` output plus "seconds" (wall time per pair, mean).
    """
    reg = (model_or_registrar if isinstance(model_or_registrar, Registrar)
           else Registrar(model_or_registrar, cfg, device))
    n = len(dataset)
    if n == 0:
        raise ValueError("the evaluation set has no pairs (check --root, --split, --frames)")
    idx = np.arange(n) if not max_pairs or max_pairs >= n else np.unique(
        np.linspace(0, n - 1, max_pairs).round().astype(int))
    pic_idx = set(idx[np.unique(np.linspace(0, len(idx) - 1, pictures).round().astype(int))]
                  .tolist()) if pictures else set()
    out_dir = Path(out_dir) if out_dir is not None else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    cap = _Capture(reg.model)
    records, times, pic_count = [], [], 0
    try:
        for i in tqdm(idx, desc="a2si-eval", disable=not progress, mininterval=5.0):
            s = dataset[int(i)]
            t0 = time.perf_counter()
            res = reg.register(s.image, s.K, s.points, s.colors if colors else None)
            times.append(time.perf_counter() - t0)
            outputs, inputs = cap.outputs, cap.inputs
            coarse = coarse_matching(outputs.img_feats_c, outputs.pcd_feats_c,
                                     outputs.pcd_patch_mask, reg.cfg.matching)
            overlap = patch_overlap_matrix(outputs, network_depth(s.depth, outputs.image_size),
                                           inputs.K, s.T_cam_from_cloud,
                                           reg.cfg.interaction.image_levels, pir_pixel_stride)
            pairs = torch.stack([coarse.img_indices, coarse.pcd_indices], 1).cpu().numpy()
            rec = evaluate_pair(s.scene, s.name, s.T_cam_from_cloud, s.points,
                                T_est=res.T_cam_from_cloud if res.registered else None,
                                pixels=res.pixels, corr_points=res.points, depth=s.depth, K=s.K,
                                patch_pairs=pairs, patch_overlap=overlap)
            rec.update(num_inliers=int(res.num_inliers), reason=res.reason,
                       pose_source=res.pose_source, view_inliers=int(res.view_inliers),
                       time_ms=1000.0 * times[-1], seq=s.seq, image_index=s.image_index,
                       fragment=None if s.fragment_frames is None else list(s.fragment_frames),
                       gap=None if s.fragment_frames is None
                       else fragment_gap(s.image_index, s.fragment_frames))
            records.append(rec)
            if int(i) in pic_idx and out_dir is not None:
                pic_count += 1
                save_correspondence_picture(out_dir / f"corr_{pic_count}.png", s, res.pixels,
                                            res.points, rec)
    finally:
        cap.close()
    result = aggregate(records)
    result["seconds_per_pair"] = float(np.mean(times))
    if out_dir is not None:
        save_rmse_plot(out_dir / "rmse.png", records)
    return result


def open_eval_dataset(dataset: str, root: str, split: str, frames: str | None,
                      image_stride: int, cache_dir: str | None, progress: bool,
                      fragment_frames: int | None = None):
    """``a2si-eval``'s pairs: ``--dataset`` and ``--root`` as a data spec, through
    ``sources.open_pairs`` (the same selection as ``a2si-train``'s)."""
    return open_pairs(eval_spec(dataset, root), split, frames, image_stride,
                      Path(cache_dir) if cache_dir else None, progress, fragment_frames)


def eval_spec(dataset: str, root: str) -> str:
    """--dataset and --root as an a2si-train --data SPEC."""
    return root if dataset == "manifest" else f"{dataset}:{root}"


def read_spec_cameras(specs: list[str], frames: str | None, split: str) -> Cameras:
    """Camera poses of the frames of ``specs`` (--data SPECs) in ``frames`` (START:END[,...])
    and ``split``, as a2si-train selects them."""
    ranges = parse_frames(frames)
    cams = Cameras()
    for spec in specs:
        dataset, root = raw_source(spec)
        cams = cams.union(read_cameras(dataset, root, ranges, split))
    return cams


def generalisation_report(records: list[dict], train: Cameras | None = None,
                          evaluated: Cameras | None = None,
                          max_angle_deg: float = DEFAULT_MAX_ANGLE_DEG) -> dict:
    """RR / IR per image-fragment gap and, with ``train`` (the training cameras) and
    ``evaluated`` (poses of the evaluated images), per view distance: ``bucket_report``.

    Adds "view_distance" (m, inf = no training view) to each record when measured. The gap
    table is left out when a record has no gap (pairs not built from a manifest).
    """
    gaps = [r.get("gap") for r in records]
    distances = None
    if train is not None:
        distances = [train.view_distance(r["scene"],
                                         evaluated.pose(r["scene"], r["seq"], r["image_index"]),
                                         max_angle_deg) for r in records]
        for r, d in zip(records, distances):
            r["view_distance"] = d
    report = bucket_report([r["RR"] > 0 for r in records], [r["IR"] for r in records],
                           gap=None if any(g is None for g in gaps) else gaps,
                           distances=distances,
                           views=[(r["scene"], r["seq"], r["image_index"]) for r in records])
    return {"max_angle_deg": max_angle_deg, **report}


def build_parser() -> argparse.ArgumentParser:
    """``a2si-eval``'s command line."""
    ap = argparse.ArgumentParser(prog="a2si-eval", description=(
        "Evaluate a checkpoint (default: the shipped one) on a dataset: IR, FMR, RR, PIR, RRE, "
        "RTE per scene and their mean, in the layout of the paper's Table 1."))
    ap.add_argument("--dataset", required=True, choices=["7scenes", "rgbdv2", "synthetic",
                                                         "manifest"],
                    help="raw layout of --root ('synthetic': a folder from a2si-synth; "
                         "'manifest': a prepared manifest from a2si-prepare)")
    ap.add_argument("--root", required=True)
    ap.add_argument("--split", default="all", choices=["train", "val", "test", "all"])
    ap.add_argument("--frames", default=None, metavar="START:END[,...]",
                    help="frame range(s), END exclusive (e.g. 450:600)")
    ap.add_argument("--image-stride", type=int, default=25)
    ap.add_argument("--fragment-frames", type=int, default=None,
                    help="depth frames fused per cloud (raw roots; default the paper's 25)")
    ap.add_argument("--checkpoint", default=None, help=f"default: {DEFAULT_CHECKPOINT}")
    ap.add_argument("--variant", default=None, help="expected variant of the checkpoint "
                    "(M1-M8); with --random-weights, the variant to build")
    ap.add_argument("--preset", default="live", choices=sorted(PRESETS),
                    help="with --random-weights only")
    ap.add_argument("--random-weights", action="store_true",
                    help="evaluate an untrained model (a floor for comparison, smoke tests)")
    ap.add_argument("--json", required=True, help="output JSON")
    ap.add_argument("--out-dir", default=None, help="pictures and the RMSE plot")
    ap.add_argument("--pictures", type=int, default=4, help="correspondence pictures to save")
    ap.add_argument("--max-pairs", type=int, default=0, help="0 = all")
    ap.add_argument("--cache-dir", default=None, help="where raw roots are prepared (reused)")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="inference setting override (matching.* or pnp.*), e.g. "
                         "pnp.iterations=50000; repeatable")
    ap.add_argument("--model-name", default=None, help="row label of the table")
    ap.add_argument("--train-data", action="append", default=[], metavar="SPEC",
                    help="the training run's --data (repeatable): report each image's distance "
                         "to the training views and RR per distance bucket")
    ap.add_argument("--train-frames", default=None, metavar="START:END[,...]",
                    help="the training run's --frames (e.g. 0:275,475:600; default all)")
    ap.add_argument("--train-split", default="all", choices=["train", "val", "test", "all"],
                    help="the training run's --split")
    ap.add_argument("--no-colors", action="store_true",
                    help="register without the clouds' colours (a point.use_color model's "
                         "colourless mode)")
    ap.add_argument("--quiet", action="store_true")
    return ap


def main(argv=None) -> int:
    """``a2si-eval``: evaluate a checkpoint, print the table, write the JSON; 2 on bad input."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S")
    try:
        if args.threads:
            torch.set_num_threads(args.threads)
        if args.random_weights:
            if args.checkpoint:
                raise ValueError("--random-weights and --checkpoint exclude each other")
            reg = Registrar.from_config(make_config(args.preset, args.variant or "M8"), args.device)
            source = "random"
        else:
            path = args.checkpoint or DEFAULT_CHECKPOINT
            if not Path(path).is_file():
                raise ValueError(f"checkpoint '{path}' not found (train one with a2si-train, or "
                                 "pass --random-weights)")
            reg = Registrar.from_checkpoint(path, args.device)
            source = str(path)
            if args.variant and reg.cfg.variant != args.variant:
                raise ValueError(f"{path} is variant {reg.cfg.variant}, not {args.variant}")
        if args.overrides:
            reg = Registrar(reg.model, apply_inference_overrides(reg.cfg, args.overrides),
                            reg.device, reg.metadata)
        if args.train_frames and not args.train_data:
            raise ValueError("--train-frames needs --train-data")
        # Both camera sets are read before the evaluation, so a wrong root fails at once.
        train_cams = evaluated_cams = None
        if args.train_data:
            train_cams = read_spec_cameras(args.train_data, args.train_frames, args.train_split)
            evaluated_cams = read_spec_cameras([eval_spec(args.dataset, args.root)], args.frames,
                                               "all")
        data = open_eval_dataset(args.dataset, args.root, args.split, args.frames,
                                 args.image_stride, args.cache_dir, not args.quiet,
                                 args.fragment_frames)
        res = evaluate_pairs(reg, None, data, device=args.device, max_pairs=args.max_pairs,
                             progress=not args.quiet,
                             pictures=args.pictures if args.out_dir else 0,
                             out_dir=args.out_dir, colors=not args.no_colors)
        generalisation = generalisation_report(res["pairs"], train_cams, evaluated_cams)
    except (ValueError, FileNotFoundError) as exc:
        print(f"a2si-eval: error: {exc}", file=sys.stderr)
        return 2
    name = args.model_name or f"A2SI-{reg.cfg.variant}"
    print(format_table1(res, name))
    by_view = sum(1 for r in res["pairs"] if r.get("pose_source") == "view")
    if by_view:
        print(f"view step (cfg.view): {by_view} of {len(res['pairs'])} poses are its; IR and "
              "FMR count the network's matches")
    print()
    print(format_report(generalisation, generalisation["max_angle_deg"]))
    if args.out_dir:
        save_generalisation_plot(Path(args.out_dir) / "generalisation.png", generalisation)
    generalisation.update(train_data=args.train_data, train_frames=args.train_frames,
                          train_split=args.train_split,
                          train_cameras=len(train_cams) if train_cams is not None else 0)
    payload = {"mean": res["mean"], "scenes": res["scenes"], "pairs": res["pairs"],
               "generalisation": generalisation,
               "seconds_per_pair": res["seconds_per_pair"], "checkpoint": source,
               "preset": reg.cfg.preset, "variant": reg.cfg.variant,
               "dataset": {"dataset": args.dataset, "root": str(args.root), "split": args.split,
                           "frames": args.frames, "image_stride": args.image_stride,
                           "fragment_frames": args.fragment_frames,
                           "max_pairs": args.max_pairs, "colors": not args.no_colors},
               "overrides": args.overrides, "config": reg.cfg.to_dict()}
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(json_safe(payload), indent=1))
    print(f"wrote {out}" + (f" and pictures in {args.out_dir}" if args.out_dir else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
