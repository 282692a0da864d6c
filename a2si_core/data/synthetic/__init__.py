"""``a2si-synth``: procedural indoor RGB-D sequences rendered by open3d ray casting.

    a2si-synth --layout 7scenes|rgbdv2 --seed S --frames N --out DIR
               [--scene NAME|NUMBER] [--sequence K] [--split train|test] [--no-noise]

A room (floor, ceiling, four painted walls) holds furniture-like boxes and cylinders with
clutter on top, counters along the walls, and wall fixtures that stand out from the wall:
framed panels, cabinets, shelves with objects. Every surface carries a solid (3-D) procedural
texture evaluated in the object's own frame, so appearance is tied to geometry and identical
from every view:
high-contrast blobs, tiles with grout, planks, stripes, dots (some repetitive on purpose) and
plain, textureless surfaces; the strong textures sit on things with relief, not on the flat
walls. Shading is Lambertian under a fixed ceiling light, view independent. The camera
follows a smooth hand-held path (slow orbit, wandering gaze, small tremor) at 640x480 with the
dataset's intrinsics.

Noise model (on by default): Kinect-like depth noise sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2 m,
dropout at grazing incidence and beyond 4.5 m, quantisation to the layout's depth unit; colour
Gaussian noise (sigma 2 DN) and a slow exposure drift. ``noise=False`` renders exact depth
(only quantised), for tests that check geometry to numerical precision.

Output, exactly the raw layouts ``a2si_core.data.readers`` reads:
- 7scenes: DIR/<scene>/seq-KK/frame-XXXXXX.{color.png,depth.png (mm),pose.txt}; with
  ``split`` the sequence is appended to DIR/<scene>/TrainSplit.txt or TestSplit.txt.
- rgbdv2: DIR/imgs/scene_NN/XXXXX-{color,depth}.png (0.1 mm), DIR/pc/NN.pose
  ("qw qx qy qz tx ty tz", world = first camera, as the real files) and DIR/pc/NN.ply (the
  room's surface, coloured, 2.5 cm voxels, in that world frame).
Room layout depends on ``seed`` only, the trajectory on (seed, sequence); the same arguments
give byte-identical files.

Writes are atomic per sequence: the frames are rendered into a hidden sibling folder
(``.seq-KK.partial-PID-*`` / ``.scene_NN.partial-PID-*``, which the readers ignore) that is
renamed into place at the end, and a completion marker (``COMPLETE_MARKER``, the render's
arguments as JSON) is written last: inside the 7-Scenes sequence folder before its rename, as
``pc/NN.a2si-synth.json`` after the RGB-D v2 files. A killed render therefore never leaves a
sequence that looks finished; ``incomplete_sequences`` lists the ones without a marker, and the
next render into the same place removes the partial folders whose process is gone.

The package, one concept per module: ``textures`` (solid procedural materials), ``room`` (the
room, its objects and the ray-casting render), ``trajectory`` (the hand-held path),
``sensor`` (depth noise and encoding), ``atomic`` (partial folders and markers), ``writers``
(the two layouts), ``scene`` (``make_scene``); the command line is here.
"""
from __future__ import annotations

import argparse
import sys

from a2si_core.data.synthetic.atomic import (COMPLETE_MARKER, RGBDV2_MARKER_SUFFIX,
                                             incomplete_sequences, partial_sibling,
                                             remove_stale_partials)
from a2si_core.data.synthetic.room import HEIGHT, WIDTH, Room, SceneObject, make_room
from a2si_core.data.synthetic.scene import SynthScene, make_scene
from a2si_core.data.synthetic.sensor import (COLOR_NOISE_DN, GRAZING_COS, KINECT_MAX_RANGE,
                                             encode_depth, kinect_depth_noise)
from a2si_core.data.synthetic.textures import TEXTURES, Material, fbm, value_noise
from a2si_core.data.synthetic.trajectory import handheld_trajectory, look_at
from a2si_core.data.synthetic.writers import LAYOUTS

__all__ = ["COLOR_NOISE_DN", "COMPLETE_MARKER", "GRAZING_COS", "HEIGHT", "KINECT_MAX_RANGE",
           "LAYOUTS", "RGBDV2_MARKER_SUFFIX", "TEXTURES", "WIDTH", "Material", "Room",
           "SceneObject", "SynthScene", "encode_depth", "fbm", "handheld_trajectory",
           "incomplete_sequences", "kinect_depth_noise", "look_at", "main", "make_room",
           "make_scene", "partial_sibling", "remove_stale_partials", "value_noise"]


def main(argv=None) -> int:
    """``a2si-synth``: render one sequence from the command line; 2 on bad arguments."""
    ap = argparse.ArgumentParser(prog="a2si-synth", description=(
        "Render a procedural indoor RGB-D sequence in the raw 7-Scenes or RGB-D Scenes v2 layout."))
    ap.add_argument("--layout", required=True, choices=LAYOUTS)
    ap.add_argument("--seed", type=int, default=0, help="room (and trajectory) seed")
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--out", required=True, help="raw dataset root to write into")
    ap.add_argument("--scene", default=None,
                    help="7scenes scene name (default synth) / rgbdv2 scene number (default 1)")
    ap.add_argument("--sequence", type=int, default=1, help="7scenes sequence number")
    ap.add_argument("--split", choices=("train", "test"), default=None,
                    help="7scenes: add the sequence to TrainSplit.txt / TestSplit.txt")
    ap.add_argument("--no-noise", action="store_true", help="exact depth and colour")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    try:
        res = make_scene(args.out, args.layout, args.seed, args.frames, args.scene,
                         args.sequence, args.split, noise=not args.no_noise,
                         progress=not args.quiet)
    except ValueError as exc:
        print(f"a2si-synth: error: {exc}", file=sys.stderr)
        return 2
    print(f"{args.frames} frames of {res.scene}/{res.sequence} -> {res.root} "
          f"({res.seconds:.1f} s)")
    return 0
