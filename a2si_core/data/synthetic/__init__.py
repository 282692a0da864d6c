"""``a2si-synth``: procedural indoor RGB-D sequences rendered by open3d ray casting.

    a2si-synth --layout 7scenes|rgbdv2 --seed S --frames N --out DIR
               [--scene NAME|NUMBER] [--sequence K] [--split train|test] [--no-noise]
               [--depth-noise simple|kinect]
               [--photo-textures DIR [--photo-frames A:B,C:D] [--photo-share F]
                [--photo-jitter S]]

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

Photo textures (``--photo-textures``, module ``photos``): a share of the surfaces (``--photo-share``,
default 0.5) carry random crops of real photographs instead, from a folder of images or a
7-Scenes root (``--photo-frames`` selects its frames: keep validation frames out), drawn from
the room's seed; the geometry stays the procedural room's.

Noise model (on by default): Kinect-like depth noise sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2 m,
dropout at grazing incidence and beyond 4.5 m, quantisation to the layout's depth unit; colour
Gaussian noise (sigma 2 DN) and a slow exposure drift. ``--depth-noise kinect`` replaces the
depth part by a structured-light model (ragged edges, disparity steps, projector shadows; see
``sensor``). ``noise=False`` renders exact depth (only quantised), for tests that check
geometry to numerical precision.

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

The package, one concept per module: ``textures`` (solid procedural materials), ``photos``
(photograph crops as materials), ``room`` (the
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
from a2si_core.data.synthetic.photos import PhotoMaterial, photo_paths, random_photo_material
from a2si_core.data.synthetic.room import HEIGHT, WIDTH, Room, SceneObject, make_room
from a2si_core.data.synthetic.scene import SynthScene, make_scene
from a2si_core.data.synthetic.sensor import (COLOR_NOISE_DN, DEPTH_NOISE, GRAZING_COS,
                                             KINECT_MAX_RANGE, encode_depth,
                                             kinect_axial_sigma, kinect_depth_noise,
                                             structured_light_depth)
from a2si_core.data.synthetic.textures import TEXTURES, Material, fbm, value_noise
from a2si_core.data.synthetic.trajectory import handheld_trajectory, look_at
from a2si_core.data.synthetic.writers import LAYOUTS

__all__ = ["COLOR_NOISE_DN", "COMPLETE_MARKER", "DEPTH_NOISE", "GRAZING_COS", "HEIGHT",
           "KINECT_MAX_RANGE", "LAYOUTS", "RGBDV2_MARKER_SUFFIX", "TEXTURES", "WIDTH",
           "Material", "PhotoMaterial", "Room", "SceneObject", "SynthScene", "encode_depth",
           "fbm", "handheld_trajectory", "incomplete_sequences", "kinect_axial_sigma",
           "kinect_depth_noise", "look_at", "main", "make_room", "make_scene",
           "partial_sibling", "photo_paths", "random_photo_material", "remove_stale_partials",
           "structured_light_depth", "value_noise"]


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
    ap.add_argument("--depth-noise", choices=DEPTH_NOISE, default="simple",
                    help="simple: axial Gaussian noise growing with z^2, grazing and range "
                         "dropout (the default, what the shipped models saw); kinect: a "
                         "Kinect v1 structured-light sensor (ragged edges, 1/8 px disparity "
                         "steps, projector shadows, no depth at grazing angles or past 4 m)")
    ap.add_argument("--photo-textures", metavar="DIR", default=None,
                    help="texture surfaces with crops of real photographs: a folder of images "
                         "or a 7-Scenes root (e.g. ../shared/data/7scenes/redkitchen); keep "
                         "validation frames out with --photo-frames")
    ap.add_argument("--photo-frames", metavar="A:B[,C:D...]", default=None,
                    help="7-Scenes frames the photos come from, END exclusive (e.g. "
                         "0:275,475:600 for the far-view split); default all")
    ap.add_argument("--photo-share", type=float, default=None, metavar="F",
                    help="fraction of the surfaces that get a photo texture (default 0.5)")
    ap.add_argument("--photo-jitter", type=float, default=None, metavar="S",
                    help="strength of the photos' colour jitter, 0 = none (default 1)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    if args.photo_textures is None and (args.photo_frames, args.photo_share,
                                        args.photo_jitter) != (None, None, None):
        ap.error("--photo-frames, --photo-share and --photo-jitter need --photo-textures")
    if args.no_noise and args.depth_noise != "simple":
        ap.error("--no-noise renders exact depth; it excludes --depth-noise")
    try:
        res = make_scene(args.out, args.layout, args.seed, args.frames, args.scene,
                         args.sequence, args.split, noise=not args.no_noise,
                         progress=not args.quiet, depth_noise=args.depth_noise,
                         photo_textures=args.photo_textures, photo_frames=args.photo_frames,
                         photo_share=0.5 if args.photo_share is None else args.photo_share,
                         photo_jitter=1.0 if args.photo_jitter is None else args.photo_jitter)
    except ValueError as exc:
        print(f"a2si-synth: error: {exc}", file=sys.stderr)
        return 2
    print(f"{args.frames} frames of {res.scene}/{res.sequence} -> {res.root} "
          f"({res.seconds:.1f} s)")
    return 0
