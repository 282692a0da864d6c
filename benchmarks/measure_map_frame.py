"""Measure map mode's per-frame cost before and after the tracking wiring of issue 19.

Not a test (a measurement, kept out of tests/). On real 7-Scenes frames with the shipped model
and one torch thread, each image is registered twice against the same map around the same
prior (the ground-truth pose moved by ``--prior-cm`` / ``--prior-deg``, about a motion model's
prediction error), alternating so that the machine's load hits both alike:

- before: the frustum crop over every map point (``frustum_mask``), full RANSAC;
- after: the crop through the per-map cell index (``MapIndex.crop``, built once per map, not
  counted per frame) and PnP seeded with the prior when the matches agree with it.

Both crops are checked to be identical. ``--sizes`` enlarges the real map with tiled copies
(``bench.tile_map``: the crop stays the real map's). Run it alone, under ``nice``:

    nice -n 19 .venv/bin/python benchmarks/measure_map_frame.py --sizes 0 5000000 --json out.json
"""
from __future__ import annotations

import a2si_core  # noqa: F401  isort: skip  (first: caps OpenBLAS at one thread)

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from a2si_core.bench.real import NODE_MAP, SHARED_DATA, prepare_real_input, tile_map
from a2si_core.geometry import make_transform
from a2si_core.localization import MapIndex, frustum_mask
from a2si_core.metrics import evaluate_pair
from a2si_core.registrar import Registrar


def main() -> None:
    """Measure and print (and with ``--json`` write) the before/after per-frame costs."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=SHARED_DATA / "7scenes")
    ap.add_argument("--scene", default="redkitchen")
    ap.add_argument("--frames", default="450:600")
    ap.add_argument("--map-frames", default="450:600")
    ap.add_argument("--image-stride", type=int, default=25)
    ap.add_argument("--sizes", type=int, nargs="+", default=[0])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--prior-cm", type=float, default=2.0)
    ap.add_argument("--prior-deg", type=float, default=1.0)
    ap.add_argument("--work", type=Path, default=Path("/tmp/a2si-measure-map-frame"))
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(1)
    args.work.mkdir(parents=True, exist_ok=True)
    if not (args.work / "map.npy").is_file():
        prepare_real_input(args.data / args.scene, args.scene, args.frames, args.image_stride,
                           1000, args.map_frames, args.work)
    with np.load(args.work / "frames.npz") as npz:
        data = dict(npz)
    base = np.load(args.work / "map.npy")
    reg = Registrar.from_checkpoint()
    crop = (NODE_MAP["crop_depth_min"], NODE_MAP["crop_depth_max"], NODE_MAP["crop_margin"])
    rng = np.random.default_rng(0)
    priors = []
    for T in data["T_cam_from_world"]:
        dR = Rotation.from_rotvec(rng.normal(size=3) / np.sqrt(3) * np.radians(args.prior_deg))
        dt = rng.normal(size=3) / np.sqrt(3) * args.prior_cm / 100
        priors.append(make_transform(dR.as_matrix(), dt) @ T)
    reg.register(data["images"][0], data["K"][0], base[frustum_mask(base, priors[0], data["K"][0],
                                                                    data["images"][0].shape[:2],
                                                                    *crop)])     # warm-up
    rows = []
    for size in args.sizes:
        world = tile_map(base, size, 2 * NODE_MAP["crop_depth_max"]) if size else base
        t0 = time.perf_counter()
        index = MapIndex(world)
        index_s = time.perf_counter() - t0
        out = {k: [] for k in ("before_ms", "after_ms", "before_crop_ms", "after_crop_ms",
                               "before_pnp_ms", "after_pnp_ms", "after_iterations")}
        ok = {"before": [], "after": []}
        for rep in range(args.repeats):
            for i, prior in enumerate(priors):
                img, K = data["images"][i], data["K"][i]
                for which in (("before", "after") if (i + rep) % 2 == 0 else ("after", "before")):
                    t0 = time.perf_counter()
                    if which == "before":
                        sel = np.flatnonzero(frustum_mask(world, prior, K, img.shape[:2], *crop))
                    else:
                        sel = index.crop(prior, K, img.shape[:2], *crop)
                    t1 = time.perf_counter()
                    res = reg.register(img, K, world[sel],
                                       prior=prior if which == "after" else None)
                    t2 = time.perf_counter()
                    out[f"{which}_ms"].append(1000 * (t2 - t0))
                    out[f"{which}_crop_ms"].append(1000 * (t1 - t0))
                    out[f"{which}_pnp_ms"].append(res.timings_ms.get("pnp", 0.0))
                    if which == "after":
                        out["after_iterations"].append(res.pnp_iterations)
                        after_sel = sel
                    else:
                        before_sel = sel
                    if rep == 0:
                        rec = evaluate_pair(args.scene, str(i), data["T_cam_from_world"][i],
                                            world[sel], T_est=res.T_cam_from_cloud
                                            if res.registered else None)
                        ok[which].append(rec["RR"])
                assert np.array_equal(before_sel, after_sel), "index crop differs from the plain crop"
        row = {"map_points": len(world), "index_s": index_s, "cells": index.num_cells,
               "frames": len(priors), "repeats": args.repeats,
               "rr_before": float(np.mean(ok["before"])), "rr_after": float(np.mean(ok["after"])),
               "loadavg": list(__import__("os").getloadavg()),
               **{k: statistics.median(v) for k, v in out.items()},
               "before_p90_ms": float(np.percentile(out["before_ms"], 90)),
               "after_p90_ms": float(np.percentile(out["after_ms"], 90))}
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
