"""``a2si-bench``: latency, memory and parameter count of the registration pipeline.

Two benchmarks, chosen with ``--model`` and ``--input``:

The product (``--model shipped --input real``, the primary table): the shipped checkpoint
(``a2si_core/weights/a2si_live.pt``, or ``--checkpoint``) through
``Registrar.from_checkpoint`` with its deployed settings (the stored matching and PnP
settings, guided re-matching included, as the node runs them by default) on real 7-Scenes
frames (``--data``, ``--scene``; default the validation tail ``--frames 450:600`` of
redkitchen, one image per 25-frame window, ``--image-stride``):

    a2si-bench --model shipped --input real --threads 1 --json OUT.json
    a2si-bench --model shipped random --input real ...   # + the same cases, random weights

- ``fragment`` mode: each image with the 25-frame fragment of its own window, fused by
  ``a2si_core.data.fragments.fuse_fragment`` (what ``a2si-bag-convert`` publishes);
- ``map`` mode: one map fused from ``--map-frames`` (default all stored frames, 25-frame
  windows merged at 2.5 cm, as ``a2si-bag-convert --clouds map`` builds it), each image
  registered against the node's crop at the ground-truth pose as the prior (the per-map
  ``localization.MapIndex``, built once per map, then ``MapIndex.crop`` per image), with the
  node's crop settings (``NODE_MAP``);
- ``flow`` (shipped model only): map mode between registrations, the optical flow following
  the map points (``a2si_core.bench.flow``: one frame in 3 of ``--frames``, anchored at the
  first image's true pose, per stage);
- map sizes (``--map-points``, default 0 = the fused map itself, 1 M, 5 M, 20 M): the real
  map enlarged synthetically by tiling translated copies of it side by side,
  ``2 x crop_depth_max`` apart, so that the crop (and so the registration input) is the real
  map's whatever the size and only what scales with the map shows: map build, the
  global-search grid (``search_grid.occupied_grid_crops``), the map index, the per-frame
  crop, memory.

``--blas-threads N ...`` runs every case once per value with numpy's BLAS / OpenMP pools
capped at N threads (0: the libraries' default; a2si_core caps OpenBLAS at one thread unless
OPENBLAS_NUM_THREADS is set; what the default
pool costs on an oversubscribed CPU is in docs/model.md).

Every case runs in its own subprocess (``peak_rss_mb`` is the case's own, map included). A
``random`` model in this mode is the checkpoint's config with random weights (the secondary
table: it shows what random weights leave out, PnP and the guided step being nearly free
without real matches).

Random weights on a synthetic room (``--model random --input synthetic``, the default and
the behaviour before the product benchmark existed): end-to-end cases for every preset x
variant x cloud size at the preset's network image size, plus every extra ``--image`` size
(network input, overriding ``image_size``) at the middle cloud size, on a synthetic textured
room (back wall, floor, a box) rendered at 480x640 with the requested number of surface
points. Latency does not depend on the weights except through the matches, so these rows
leave out most of PnP's and all of the guided step's cost. Then the coarse interaction alone
(M1 [self, cross] x 3 transformer vs M8 agents + RAI) at several token counts (image patches
+ superpoints, half each), to show M8 growing linearly and M1 quadratically; the log-log slope
of time vs tokens is printed.

JSON, real input: {"results": [{model, input, mode, map_points, map_source, frames, repeats,
total_ms (median per frame: crop + registration), total_p90_ms, cpu_ms (median process CPU
time per frame, all threads: closer to the work than wall time), stages_ms {stage: median wall ms,
with "crop" in map mode}, cloud_points (median registered cloud), map_build_ms,
search_grid_ms, search_grid_crops, map_index_ms (building the MapIndex once), map_mb, peak_rss_mb, threads (torch), blas_threads (the
OPENBLAS_NUM_THREADS cap, 0 = none), device, registered, rr (share with
RMSE < 10 cm over the registered cloud), rte_median_m, rre_median_deg, checkpoint, settings,
loadavg [1, 5, 15 min] at the case's start}], "map": {frames, points, build_ms}, "env": {...,
"loadavg_start", "loadavg_end"}}.
JSON, synthetic input: {"results": [{preset, variant, device, points, points_fine,
superpoints, patches_image, patches_total, image [H, W], input_image [H0, W0], total_ms
(median wall), cpu_ms (median process CPU time of one registration), stages_ms {stage: median
wall}, coarse_interaction_ms, peak_rss_mb, params, repeats, model "random", input
"synthetic"}], "interaction_scaling": [{variant, device, d_model, tokens, ms, cpu_ms}],
"slopes": {variant: slope of log time vs log tokens}, "slope_time": which time the slope used,
"env": {...}}.

Modules: ``real`` (the product benchmark), ``synthetic`` (random weights, synthetic room,
interaction scaling), ``cases`` (timing loop, one case per subprocess); the command line is
here (``python -m a2si_core.bench --case JSON`` runs one case, as the subprocesses do).
"""
from __future__ import annotations

import argparse
import json

import torch

from a2si_core.bench.flow import run_flow_case
from a2si_core.bench.real import (DEFAULT_FRAMES, DEFAULT_MAP_FRAMES, DEFAULT_MAP_POINTS,
                                  NODE_MAP, SHARED_DATA, main_real, prepare_real_input,
                                  run_real_case, tile_map)
from a2si_core.bench.synthetic import (DEFAULT_POINTS, DEFAULT_TOKENS, INPUT_IMAGE,
                                       interaction_scaling, main_synthetic, parse_image, run_case,
                                       synthetic_scene)

__all__ = ["DEFAULT_FRAMES", "DEFAULT_MAP_FRAMES", "DEFAULT_MAP_POINTS", "DEFAULT_POINTS",
           "DEFAULT_TOKENS", "INPUT_IMAGE", "NODE_MAP", "SHARED_DATA", "interaction_scaling",
           "main", "main_real", "main_synthetic", "prepare_real_input", "run_case",
           "run_real_case", "synthetic_scene", "tile_map"]


def main(argv: list[str] | None = None) -> int:
    """``a2si-bench``: the product benchmark (``--input real``) or the synthetic one."""
    parser = argparse.ArgumentParser(prog="a2si-bench", description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", nargs="+", choices=("random", "shipped"), default=["random"],
                        help="shipped: the trained checkpoint (real input only); random: "
                             "random weights (the secondary table)")
    parser.add_argument("--input", choices=("synthetic", "real"), default="synthetic",
                        help="synthetic room (preset x variant sweep) or real 7-Scenes frames")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=5,
                        help="timed runs per case (real input: passes over the frames)")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    parser.add_argument("--json", help="write the results here")
    syn = parser.add_argument_group("synthetic input")
    syn.add_argument("--preset", nargs="+", default=["live", "paper"])
    syn.add_argument("--variant", nargs="+", default=["M1", "M8"])
    syn.add_argument("--points", nargs="+", type=int, default=list(DEFAULT_POINTS))
    syn.add_argument("--image", nargs="*", type=parse_image, default=[],
                     help="extra network input sizes HxW (besides each preset's own)")
    syn.add_argument("--tokens", nargs="*", type=int, default=list(DEFAULT_TOKENS),
                     help="token counts for the interaction-only sweep (none: skip it)")
    rl = parser.add_argument_group("real input")
    rl.add_argument("--blas-threads", nargs="+", type=int, default=[0],
                    help="cap numpy's BLAS / OpenMP threads in each case; every value is one "
                         "set of cases (0: the libraries' default, as the node runs)")
    rl.add_argument("--checkpoint", help="model file (default: the shipped a2si_live.pt); "
                                         "random weights use its config")
    rl.add_argument("--data", default=str(SHARED_DATA / "7scenes"), help="7-Scenes root")
    rl.add_argument("--scene", default="redkitchen")
    rl.add_argument("--frames", default=DEFAULT_FRAMES, help="image frames START:END")
    rl.add_argument("--image-stride", type=int, default=25,
                    help="every Nth frame of --frames is an image (25: one per fragment window)")
    rl.add_argument("--max-frames", type=int, default=1_000_000, help="at most this many images")
    rl.add_argument("--map-frames", default=DEFAULT_MAP_FRAMES, help="frames fused into the map")
    rl.add_argument("--map-points", nargs="*", type=int, default=list(DEFAULT_MAP_POINTS),
                    help="map-mode cases: 0 = the fused real map, N = it tiled to N points "
                         "(none: fragment mode only)")
    parser.add_argument("--case", help=argparse.SUPPRESS)   # internal: one case, JSON in/out
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.case:
        case = json.loads(args.case)
        if case["input"] != "real":
            row = run_case(case)
        elif case["mode"] == "flow":
            row = run_flow_case(case)
        else:
            row = run_real_case(case)
        print(json.dumps(row))
        return 0
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error("CUDA requested but torch.cuda.is_available() is False")
    if args.input == "real":
        return main_real(args, parser)
    if args.model != ["random"]:
        parser.error("the synthetic sweep builds presets and variants with random weights: "
                     "benchmark the shipped model with --input real")
    return main_synthetic(args, parser)


