"""``a2si-demo``: the whole system end to end, in one command (the README's ``./run demo``).

1. Builds the input bag: the real 7-Scenes redkitchen frames 450-599 (every 5th image, each
   with its 25-frame fragment) when ``../shared/data`` is present, otherwise a synthetic
   room rendered on the spot (``a2si_core.data.synthetic``).
2. Replays it live through ``register_node`` (its own process) with the shipped model
   (``a2si_core/weights/a2si_live.pt``; random weights with a warning when absent), records
   the node's poses and diagnostics, and compares them with the ground truth.
3. Prints the summary and where the JSON, CSV and plots are.

ROS settings for the processes it starts (when not set already): loopback-only discovery,
a ROS_DOMAIN_ID, a temporary ROS_LOG_DIR and the project's Fast DDS profile.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

from bags.convert import convert
from bags.evaluate import REPO, ros_environment, run_evaluation

SHARED_DATA = Path(os.environ.get("A2SI_SHARED_DATA", REPO.parent / "shared" / "data"))
SHIPPED = REPO / "a2si_core" / "weights" / "a2si_live.pt"
REAL_FRAMES = "450:600"         # the validation tail of the stored redkitchen frames
REAL_STRIDE = 5                 # 30 images, 6 fragments
SYNTH_FRAMES = 50               # two fragment windows; ~1 s of rendering per frame here
SYNTH_STRIDE = 5
DEMO_RATE = 0.1                 # bag time x0.1: an image every 1.7 s, several times the model's latency


def build_input(work: Path, force_synthetic: bool = False) -> tuple[Path, str]:
    """The demo bag (rebuilt each run) and a line saying what it holds."""
    bag = work / "demo_bag"
    if bag.exists():
        shutil.rmtree(bag)
    redkitchen = SHARED_DATA / "7scenes" / "redkitchen"
    if redkitchen.is_dir() and not force_synthetic:
        convert("7scenes", SHARED_DATA / "7scenes", bag, scene="redkitchen",
                frames=REAL_FRAMES, clouds="fragments", stride=REAL_STRIDE)
        return bag, (f"7-Scenes redkitchen frames {REAL_FRAMES} (every {REAL_STRIDE}th image, "
                     f"25-frame fragments) from {redkitchen}")
    scene = work / "synthetic_scene"
    if scene.exists():
        shutil.rmtree(scene)
    convert("synthetic", scene, bag, clouds="fragments", stride=SYNTH_STRIDE,
            synth_frames=SYNTH_FRAMES)
    return bag, f"synthetic room, {SYNTH_FRAMES} rendered frames (every {SYNTH_STRIDE}th image)"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="a2si-demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--out-dir", default="out/demo", help="where the bag, JSON, CSV and plots go")
    p.add_argument("--rate", type=float, default=DEMO_RATE, help="live replay speed factor")
    p.add_argument("--checkpoint", default=None, help="model (default: the shipped one)")
    p.add_argument("--synthetic", action="store_true",
                   help="use a synthetic scene even when the real sample data is present")
    a = p.parse_args(argv)
    t0 = time.monotonic()
    os.environ.update(ros_environment())
    work = Path(a.out_dir).resolve()
    work.mkdir(parents=True, exist_ok=True)
    checkpoint = a.checkpoint
    if checkpoint is None and not SHIPPED.is_file():
        print(f"[a2si-demo] WARNING: no shipped model at {SHIPPED}: the node runs with RANDOM "
              "weights, so expect (almost) no registrations. Pass --checkpoint PATH to use a "
              "trained model.", file=sys.stderr)
    model = checkpoint or (str(SHIPPED) if SHIPPED.is_file() else "random weights")
    print(f"[a2si-demo] ROS_DOMAIN_ID={os.environ['ROS_DOMAIN_ID']} (loopback only), "
          f"logs in {os.environ['ROS_LOG_DIR']}")
    try:
        bag, what = build_input(work, a.synthetic)
        print(f"[a2si-demo] input: {what}\n[a2si-demo] bag: {bag}\n[a2si-demo] model: {model}")
        summary = run_evaluation(bag, work / "live.json", live=True, rate=a.rate,
                                 checkpoint=checkpoint, out_dir=work)
    except (ValueError, RuntimeError) as exc:
        print(f"a2si-demo: error: {exc}", file=sys.stderr)
        return 2
    print(f"[a2si-demo] done in {time.monotonic() - t0:.0f} s: {summary['registered']}/"
          f"{summary['frames']} frames got a pose, RR {100 * summary['RR']:.1f} %, median "
          f"latency {summary['latency_ms_median']:.0f} ms, {summary['dropped']} dropped.\n"
          f"[a2si-demo] trajectory plot: {summary['trajectory_plot']}\n"
          f"[a2si-demo] error plot:      {summary['error_plot']}\n"
          f"[a2si-demo] per-frame CSV:   {summary['csv']}\n"
          f"[a2si-demo] node log:        {summary['node_log']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
