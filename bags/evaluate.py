"""``a2si-bag-eval``: evaluate registration on a bag against its ``/ground_truth/pose``.

    a2si-bag-eval BAG [--live] [--rate R] [--checkpoint PATH] --json OUT.json [--out-dir DIR]

- offline (default): reads every synchronised (image, camera_info, cloud) of the bag and runs
  the ``Registrar`` on it directly, through the node's own per-image policy
  (``a2si_core.localizer.Localizer``: acceptance gate, map crops, tracker, global search);
  no frame is dropped, latency is the time of that call.
- ``--live``: starts ``register_node`` as its own process, replays the bag into live topics
  (serialized messages as recorded, ``--rate`` x real time), records the node's pose and
  ``/diagnostics``, then stops everything. A published image the node answered with no pose
  within the drain time is counted as not registered if the node reported a failure for it,
  and as dropped otherwise.

Both print and write the summary (``--json``), a per-frame CSV, a top-view trajectory plot
(ground truth vs estimate) and an error-over-time plot (``--out-dir``, default: next to the
JSON). Metrics follow a2si_core.metrics: a frame is *registered* when a pose came out, and
*successful* when that pose's RMSE over the frame's cloud is < 10 cm; RR is successful frames
over all frames; RRE/RTE statistics are over successful frames, as the paper reports them.

Modules: ``bags.records`` (a frame's outcome, scored), ``bags.evaluate_offline``,
``bags.evaluate_live``, ``bags.report`` (summary, CSV, plots); this one runs them and is the
command line. Their public names stay importable from here.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from a2si_core.metrics import json_safe
from a2si_ros.environment import FASTDDS_PROFILE, ros_environment
from bags.evaluate_live import (DIAGNOSTICS_TOPIC, NODE_POSE_TOPIC, REPO, evaluate_live,
                                initial_pose_text, node_command)
from bags.evaluate_offline import evaluate_offline, node_parameters
from bags.records import FrameRecord, frame_record, map_from_cloud
from bags.replay import inspect_bag
from bags.report import print_summary, summarize, trajectory_view, write_csv, write_plots

__all__ = ["DIAGNOSTICS_TOPIC", "FASTDDS_PROFILE", "NODE_POSE_TOPIC", "REPO", "FrameRecord",
           "evaluate_live", "evaluate_offline", "frame_record",
           "inspect_bag", "main", "map_from_cloud", "node_command", "node_parameters",
           "print_summary", "ros_environment", "run_evaluation", "summarize",
           "trajectory_view", "write_csv", "write_plots"]


def run_evaluation(bag: str | Path, json_path: str | Path, live: bool = False,
                   rate: float = 1.0, checkpoint: str | None = None,
                   out_dir: str | Path | None = None, node_args: list[str] | None = None,
                   domain_id: int | None = None, progress: bool = True,
                   initial_pose: bool = False,
                   initial_pose_error: tuple[float, float] = (0.0, 0.0)) -> dict:
    """Evaluate, print, and write JSON + CSV + plots; returns the summary dict.
    ``initial_pose`` (map bags): the node (or, offline, its localizer) gets the first image's
    true pose as its prior first, moved and turned by ``initial_pose_error`` (metres,
    degrees) and given RViz's covariance (live: on /initialpose, as RViz sends it)."""
    node_args = legacy_map_up(inspect_bag(bag).custom, node_args)
    json_path = Path(json_path)
    out_dir = Path(out_dir) if out_dir else json_path.parent
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    if live:
        records, extras = evaluate_live(bag, rate=rate, checkpoint=checkpoint, out_dir=out_dir,
                                        node_args=node_args, domain_id=domain_id,
                                        progress=progress, initial_pose=initial_pose,
                                        initial_pose_error=initial_pose_error)
    else:
        records = evaluate_offline(bag, checkpoint=checkpoint, progress=progress,
                                   node_args=node_args, initial_pose=initial_pose,
                                   initial_pose_error=initial_pose_error)
        extras = {"initial_pose": initial_pose_text(initial_pose, initial_pose_error)}
    params = node_parameters(node_args)
    for name in ("map_file", "map_paint_file"):
        if params[name]:
            extras[name] = params[name]
    if not records:
        raise ValueError(f"bag '{bag}' has no image with camera_info and a cloud before it")
    summary = summarize(records, live, extras)
    stem = json_path.stem
    csv_path = out_dir / f"{stem}_frames.csv"
    write_csv(records, csv_path)
    traj, errors = write_plots(records, out_dir, Path(bag).name)
    if checkpoint is None:
        from a2si_core.registrar import DEFAULT_CHECKPOINT
        checkpoint = (f"shipped default ({DEFAULT_CHECKPOINT})" if DEFAULT_CHECKPOINT.is_file()
                      else "none: random weights (no shipped checkpoint)")
    summary.update(bag=str(bag), checkpoint=str(checkpoint), csv=str(csv_path),
                   trajectory_plot=str(traj), error_plot=str(errors))
    json_path.write_text(json.dumps(json_safe(summary), indent=2) + "\n")
    print_summary(summary)
    print(f"  per-frame CSV {csv_path}\n  plots {traj} {errors}\n  summary {json_path}")
    return summary


def legacy_map_up(custom: dict, node_args: list[str] | None) -> list[str] | None:
    """``node_args`` with ``map_up`` for a map bag that a2si-bag-convert wrote before it
    turned maps z up (2026-12-24): a real recording's map is then in its first camera's frame,
    y down (``convert.WORLD_UP``), and the view search needs that up axis. Unchanged when the
    bag says how its map frame was made, is no such bag, or the caller sets map_up."""
    from bags.convert import WORLD_UP
    args = list(node_args or [])
    dataset = custom.get("a2si.dataset", "")
    if custom.get("a2si.clouds") != "map" or "a2si.map_from_world" in custom or \
            dataset not in WORLD_UP or any(a.startswith("map_up:=") for a in args):
        return node_args
    return args + ["-p", f"map_up:={list(WORLD_UP[dataset])}"]


def main(argv: list[str] | None = None) -> int:
    """``a2si-bag-eval``: evaluate one bag from the command line; 2 on a bad bag or a failed run."""
    p = argparse.ArgumentParser(prog="a2si-bag-eval", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bag", help="rosbag2 folder (or .mcap / .db3 file) from a2si-bag-convert")
    p.add_argument("--live", action="store_true",
                   help="replay through a register_node process instead of calling the Registrar")
    p.add_argument("--rate", type=float, default=1.0, help="live replay speed factor (1 = real time)")
    p.add_argument("--checkpoint", default=None,
                   help="model checkpoint (default: the shipped a2si_core/weights model)")
    p.add_argument("--json", required=True, help="summary JSON to write")
    p.add_argument("--out-dir", default=None, help="CSV and plots (default: the JSON's folder)")
    p.add_argument("--node-arg", action="append", default=[],
                   help="extra ROS argument for the node, e.g. --node-arg=-p --node-arg=preset:=live")
    p.add_argument("--initial-pose", action="store_true",
                   help="map bags: send the first image's ground-truth camera pose to the "
                        "node's prior_pose topic before the replay (as RViz's 2D Pose Estimate "
                        "would; offline: the localizer's prior), so the run measures tracking, "
                        "not the first global search")
    p.add_argument("--initial-pose-error", default=None, metavar="M,DEG",
                   help="with --initial-pose: move that pose M metres sideways and turn it "
                        "DEG degrees, and give it RViz's 2D Pose Estimate covariance (0.5 m, "
                        "15 deg), as a person's rough initial pose comes (live: sent to "
                        "/initialpose as the base's pose, as RViz sends it)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    try:
        error = (0.0, 0.0)
        if a.initial_pose_error is not None:
            if not a.initial_pose:
                raise ValueError("--initial-pose-error needs --initial-pose")
            error = _pose_error(a.initial_pose_error)
        run_evaluation(a.bag, a.json, live=a.live, rate=a.rate, checkpoint=a.checkpoint,
                       out_dir=a.out_dir, node_args=a.node_arg, progress=not a.no_progress,
                       initial_pose=a.initial_pose, initial_pose_error=error)
    except (ValueError, RuntimeError) as exc:
        print(f"a2si-bag-eval: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())


def _pose_error(text: str) -> tuple[float, float]:
    """``--initial-pose-error M,DEG`` -> (metres, degrees); ValueError naming the problem."""
    parts = text.split(",")
    try:
        metres, degrees = (float(v) for v in parts)
    except ValueError:
        raise ValueError(f"--initial-pose-error wants M,DEG (e.g. 0.5,15), got {text!r}") from None
    if not (np.isfinite(metres) and np.isfinite(degrees)):
        raise ValueError(f"--initial-pose-error must be finite, got {text!r}")
    return metres, degrees
