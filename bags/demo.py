"""``a2si-demo``: the whole system end to end, in one command (the README's ``./run demo``).

1. Builds the input bag. By default the node's main job, map mode: the real 7-Scenes
   redkitchen far-view validation frames 300-449 of ``../shared/data`` (a map fused from
   them, an image every 5 frames at 6 Hz). ``--fragment``: the frames 450-599, every 5th
   image with its 25-frame fragment. Without the real frames (or with ``--synthetic``), a
   synthetic room rendered on the spot (``a2si_core.data.synthetic``), in fragment mode.
2. Replays it live through ``register_node`` (its own process) with the shipped model
   (``a2si_core/weights/a2si_live.pt``; random weights with a warning when absent), records
   the node's poses and diagnostics, and compares them with the ground truth. Map mode
   replays at real time (1x): the node keeps the latest image and drops what arrives while
   it is busy, so the summary's drops and latency are what a camera at that rate would see on
   this machine; it starts from the first image's true pose (a user's "2D Pose Estimate"),
   or with ``--search`` from nothing (the node searches the whole map first). With
   ``--colorless`` the node ignores the map's colours, as for a lidar's map, and trusts the
   true start (``trust_initial_pose``): it paints the map from the images (``paint_map``)
   and writes what it painted to ``painted_map.ply`` (``painted_map_file``).
   Fragment mode replays at 0.1x (a registration per image, ~0.5-0.9 s here).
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
from bags.evaluate_offline import build_view_index

SHARED_DATA = Path(os.environ.get("A2SI_SHARED_DATA", REPO.parent / "shared" / "data"))
SHIPPED = REPO / "a2si_core" / "weights" / "a2si_live.pt"
REAL_FRAMES = "450:600"         # the validation tail of the stored redkitchen frames
REAL_STRIDE = 5                 # 30 images, 6 fragments
SYNTH_FRAMES = 50               # two fragment windows; ~1 s of rendering per frame here
SYNTH_STRIDE = 5
DEMO_RATE = 0.1                 # bag time x0.1: an image every 1.7 s, ~2x the node's latency here
MAP_FRAMES = "300:450"          # map mode: the far-view validation frames (docs/training.md)
MAP_STRIDE = 5                  # an image every 5 frames: 6 Hz at the recorded 30 Hz
MAP_RATE = 1.0                  # map mode: real time


def build_input(work: Path, force_synthetic: bool = False, map_mode: bool = False
                ) -> tuple[Path, str]:
    """The demo bag (rebuilt each run) and a line saying what it holds."""
    bag = work / "demo_bag"
    if bag.exists():
        shutil.rmtree(bag)
    redkitchen = SHARED_DATA / "7scenes" / "redkitchen"
    if map_mode:
        if not redkitchen.is_dir():
            raise ValueError(f"map mode needs the real redkitchen frames at {redkitchen}")
        convert("7scenes", SHARED_DATA / "7scenes", bag, scene="redkitchen", sequence="seq-01",
                frames=MAP_FRAMES, clouds="map", stride=MAP_STRIDE)
        return bag, (f"7-Scenes redkitchen frames {MAP_FRAMES} in map mode (a map fused from "
                     f"them, every {MAP_STRIDE}th image) from {redkitchen}")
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


# --colorless: where the node writes the map it painted (painted_map_file)
PAINTED_MAP = "painted_map.ply"


def node_arguments(map_mode: bool, search: bool, colorless: bool, work: Path
                   ) -> list[str] | None:
    """The node's ``-p`` arguments for the demo's mode (None: fragment mode's defaults)."""
    if not map_mode:
        return None
    args = ["-p", "mode:=map"]
    if search:
        args += ["-p", f"view_index_cache:={work / 'view_index'}"]
    if colorless:
        args += ["-p", "use_cloud_color:=false", "-p", "trust_initial_pose:=true",
                 "-p", f"painted_map_file:={work / PAINTED_MAP}"]
    return args


def main(argv: list[str] | None = None) -> int:
    """``a2si-demo``: build the input bag, replay it live through the node, print the summary.
    Returns 0, or 2 when the input or the run failed (the error is printed)."""
    p = argparse.ArgumentParser(prog="a2si-demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--out-dir", default="out/demo", help="where the bag, JSON, CSV and plots go")
    p.add_argument("--rate", type=float, default=None,
                   help=f"live replay speed factor (default: map mode {MAP_RATE}, fragment "
                        f"mode {DEMO_RATE})")
    p.add_argument("--fragment", action="store_true",
                   help="fragment mode (each image with its local cloud) on frames 450-599 "
                        "instead of map mode on the far-view frames 300-449")
    p.add_argument("--search", action="store_true",
                   help="map mode: start without a pose (the node searches the map by its "
                        "views) instead of at the first image's true pose; the map's view "
                        "index is built first, offline (minutes the first time, then kept "
                        "in OUT_DIR/view_index), so that the live node loads it at once; a "
                        "search takes seconds, so --rate 0.25 lets the 5-s clip show it")
    p.add_argument("--colorless", action="store_true",
                   help="map mode: the node ignores the map's colours (a lidar's map) and "
                        "trusts the true start (trust_initial_pose), so it paints the map from "
                        "the camera's images (paint_map) and aligns the optical flow to them")
    p.add_argument("--checkpoint", default=None, help="model (default: the shipped one)")
    p.add_argument("--synthetic", action="store_true",
                   help="a synthetic room in fragment mode even when the real frames are there")
    a = p.parse_args(argv)
    real = (SHARED_DATA / "7scenes" / "redkitchen").is_dir()
    map_mode = real and not (a.fragment or a.synthetic)
    for flag, given in (("--search", a.search), ("--colorless", a.colorless)):
        if given and not map_mode:
            p.error(f"{flag} is map mode's (the real frames, without --fragment / --synthetic)")
    if a.search and a.colorless:
        p.error("--search needs the map's colours (the node searches the map by its views), "
                "--colorless removes them")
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
        if not real:
            print(f"[a2si-demo] no real frames under {SHARED_DATA}: a synthetic room in "
                  "fragment mode instead of map mode on the real frames")
        bag, what = build_input(work, a.synthetic, map_mode)
        print(f"[a2si-demo] input: {what}\n[a2si-demo] bag: {bag}\n[a2si-demo] model: {model}")
        rate = a.rate or (MAP_RATE if map_mode else DEMO_RATE)
        node_args = node_arguments(map_mode, a.search, a.colorless, work)
        (work / PAINTED_MAP).unlink(missing_ok=True)    # only this run's, if it paints
        if a.search:
            print("[a2si-demo] --search: the map's view index first (offline; minutes on a "
                  "2-core CPU the first time, kept for the next run) ...")
            outcome = build_view_index(bag, node_args, checkpoint)
            print(f"[a2si-demo] view index ready; offline search of the first image: {outcome}")
        summary = run_evaluation(bag, work / "live.json", live=True, rate=rate,
                                 checkpoint=checkpoint, out_dir=work, node_args=node_args,
                                 initial_pose=map_mode and not a.search)
    except (ValueError, RuntimeError) as exc:
        print(f"a2si-demo: error: {exc}", file=sys.stderr)
        return 2
    latency = ("no pose" if summary["latency_ms_median"] is None else
               f"{summary['latency_ms_median']:.0f} ms (p90 {summary['latency_ms_p90']:.0f} ms)")
    late = f" ({summary['late']} of them late)" if summary.get("late") else ""
    print(f"[a2si-demo] done in {time.monotonic() - t0:.0f} s: {summary['registered']}/"
          f"{summary['frames']} frames got a pose{late}, "
          f"{summary['successful']} within 10 cm (RR "
          f"{100 * summary['RR']:.1f} %), median latency {latency}, "
          f"{summary['dropped']} dropped; "
          f"{100 * summary['answered_within_150ms']:.0f} % answered within 150 ms.\n"
          f"[a2si-demo] trajectory plot: {summary['trajectory_plot']}\n"
          f"[a2si-demo] error plot:      {summary['error_plot']}\n"
          f"[a2si-demo] per-frame CSV:   {summary['csv']}\n"
          f"[a2si-demo] node log:        {summary['node_log']}")
    painted = work / PAINTED_MAP
    if a.colorless and painted.is_file():
        print(f"[a2si-demo] painted map:     {painted} (a later run's map_paint_file for the "
              "same map without colours)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
