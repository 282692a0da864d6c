"""``a2si-bench --model shipped --input real``, the product benchmark: the shipped checkpoint
with its deployed settings on real 7-Scenes frames, in fragment mode and in map mode against
the fused map and tiled copies of it (the package docstring says what each row measures)."""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from a2si_core.bench.cases import (env_info, frame_slice, one_sequence, stage_medians,
                                   subprocess_case, timed_calls)
from a2si_core.bench.flow import FLOW_STRIDE, flow_table

SHARED_DATA = Path(os.environ.get("A2SI_SHARED_DATA",
                                  Path(__file__).resolve().parents[3] / "shared" / "data"))
DEFAULT_FRAMES = "450:600"          # redkitchen's validation tail (the model card's held-out frames)
DEFAULT_MAP_FRAMES = "0:600"        # every stored frame: the map a user would build of the room
DEFAULT_MAP_POINTS = (0, 1_000_000, 5_000_000, 20_000_000)   # 0: the fused map itself
# The node's map-mode defaults (config/register_node.yaml; tests/test_bench.py checks that
# they agree with a2si_ros.register_node.PARAMETERS). a2si_core imports no ROS, so they are
# repeated here rather than read from the node.
NODE_MAP = {"crop_depth_min": 0.1, "crop_depth_max": 6.0, "crop_margin": 0.25,
            "global_crop_size": 4.0, "global_stride": 2.0, "min_cloud_points": 50,
            "global_max_crops": 50}


def prepare_real_input(root: Path, scene: str, frames: str, image_stride: int, max_frames: int,
                       map_frames: str, out_dir: Path) -> dict:
    """Fuse the fragments and the map once, for every case's subprocess.

    Writes ``out_dir/frames.npz`` (images (F,H,W,3) uint8, K (F,3,3), T_cam_from_world (F,4,4),
    T_cam_from_fragment (F,4,4), fragment points concatenated (sum N_f,3) float32 with their
    colours (sum N_f,3) uint8 and offsets (F+1,), names), ``out_dir/map.npy`` ((N,3) float32, world frame) and
    ``out_dir/map_colors.npy`` ((N,3) uint8 RGB, the voxels' mean colours).
    Images: positions 0, ``image_stride``, ... of the ``frames`` selection (the first
    ``max_frames``), each with the fragment of its own 25-frame window (as
    ``a2si-bag-convert`` pairs them). ``build_ms`` is the map's fusion time, whether its
    windows were fused for it or for the fragments.
    Returns {frames, map: {frames, points, build_ms}, sequence}.
    """
    from a2si_core.data.fragments import (FRAGMENT_FRAMES, VOXEL_SIZE, fragment_windows,
                                          fuse_fragment, voxel_means)
    from a2si_core.geometry import invert_transform, transform_points

    seq = one_sequence(root, scene, frame_slice(frames))
    windows = fragment_windows(seq.frames)
    if not windows:
        raise ValueError(f"frames {frames} hold no complete {FRAGMENT_FRAMES}-frame window")
    picked = [(w, f) for i, w in enumerate(windows) for k, f in enumerate(w)
              if (i * FRAGMENT_FRAMES + k) % image_stride == 0][:max_frames]
    fused: dict[tuple[int, int], tuple] = {}      # (first, last frame index) -> (Fragment, ms)

    def fuse(window) -> tuple:
        """The map's 25-frame chunks are often fragment windows too: fuse each once."""
        key = (window[0].index, window[-1].index)
        if key not in fused:
            t0 = time.perf_counter()
            # with colours: the map's are the alignment's (the flow rows)
            fused[key] = (fuse_fragment(window, with_colors=True),
                          1000.0 * (time.perf_counter() - t0))
        return fused[key]

    images, Ks, T_world, T_frag, clouds, cloud_colors, names = [], [], [], [], [], [], []
    for window, frame in tqdm(picked, desc="bench: fragments", unit="image"):
        frag = fuse(window)[0]
        images.append(frame.load_color())
        Ks.append(frame.K)
        T_world.append(invert_transform(frame.T_world_from_cam))
        T_frag.append(invert_transform(frame.T_world_from_cam) @ frag.T_world_from_fragment)
        clouds.append(frag.points)
        cloud_colors.append(frag.colors)
        names.append(f"{seq.scene}/{seq.name}/frame-{frame.index:06d}")
    np.savez(out_dir / "frames.npz", images=np.stack(images), K=np.stack(Ks),
             T_cam_from_world=np.stack(T_world), T_cam_from_fragment=np.stack(T_frag),
             fragments=np.concatenate(clouds), fragment_colors=np.concatenate(cloud_colors),
             offsets=np.cumsum([0] + [len(c) for c in clouds]), names=np.array(names))

    map_seq = one_sequence(root, scene, frame_slice(map_frames))
    chunks = [map_seq.frames[i:i + FRAGMENT_FRAMES]
              for i in range(0, len(map_seq.frames), FRAGMENT_FRAMES)]
    parts, color_parts, build_ms = [], [], 0.0
    for chunk in tqdm(chunks, desc="bench: map", unit="window"):
        frag, ms = fuse(chunk)
        t0 = time.perf_counter()
        parts.append(transform_points(frag.T_world_from_fragment, frag.points.astype(np.float64)))
        color_parts.append(frag.colors.astype(np.float64))
        build_ms += ms + 1000.0 * (time.perf_counter() - t0)
    t0 = time.perf_counter()
    points, rgb = voxel_means(np.concatenate(parts), VOXEL_SIZE, np.concatenate(color_parts))
    world_map = np.ascontiguousarray(points, dtype=np.float32)
    build_ms += 1000.0 * (time.perf_counter() - t0)
    np.save(out_dir / "map.npy", world_map)
    np.save(out_dir / "map_colors.npy", np.clip(np.round(rgb), 0, 255).astype(np.uint8))
    return {"frames": names, "sequence": f"{seq.scene}/{seq.name}",
            "map": {"frames": map_frames, "points": int(len(world_map)), "build_ms": build_ms}}


def tile_map(base: np.ndarray, num_points: int, gap: float) -> np.ndarray:
    """A synthetic enlargement: (N_b,3) map -> (num_points,3) float32 of translated copies of
    it on an x-y grid, ``gap`` metres between neighbouring copies' bounding boxes; copy 0 is
    ``base`` itself (so its ground-truth poses hold) and the last copy is cut short."""
    if num_points < len(base):
        raise ValueError(f"map size {num_points:,} is below the real map's {len(base):,} points")
    pitch = base.max(axis=0) - base.min(axis=0) + gap
    tiles = -(-num_points // len(base))
    side = math.ceil(math.sqrt(tiles))
    out = np.empty((num_points, 3), dtype=np.float32)
    for t in range(tiles):
        i, j = divmod(t, side)
        n = min(len(base), num_points - t * len(base))
        shift = np.array([i * pitch[0], j * pitch[1], 0.0], dtype=np.float32)
        out[t * len(base):t * len(base) + n] = base[:n] + shift
    return out


def _real_registrar(case: dict):
    from a2si_core.checkpoint import load_checkpoint
    from a2si_core.registrar import Registrar
    if case["model"] == "shipped":
        return Registrar.from_checkpoint(case["checkpoint"], device=case["device"])
    return Registrar.from_config(load_checkpoint(case["checkpoint"]).config, device=case["device"])


def _median_or_none(values: list[float]) -> float | None:
    values = [v for v in values if not math.isnan(v)]
    return statistics.median(values) if values else None


def run_real_case(case: dict) -> dict:
    """One real-input case in this process (a fresh subprocess of ``main``): ``mode``
    "fragment" or "map" (``map_points`` 0 = the fused real map, else ``tile_map``'s size)."""
    from a2si_core.localization import MapIndex
    from a2si_core.metrics import evaluate_pair
    from a2si_core.search_grid import occupied_grid_crops

    loadavg = list(os.getloadavg())
    reg = _real_registrar(case)
    work = Path(case["work_dir"])
    with np.load(work / "frames.npz") as npz:
        data = dict(npz)            # an NpzFile would re-read an array on every access
    names = [str(n) for n in data["names"]]
    row = {"model": case["model"], "input": "real", "mode": case["mode"],
           "map_points": None, "map_source": None, "map_build_ms": None,
           "search_grid_ms": None, "search_grid_crops": None, "map_index_ms": None,
           "map_mb": None}
    world_map = map_colors = None
    if case["mode"] == "map":
        world_map = np.load(work / "map.npy")
        map_colors = np.load(work / "map_colors.npy")
        row["map_source"] = "fused"
        if case["map_points"]:
            t0 = time.perf_counter()
            world_map = tile_map(world_map, case["map_points"], 2 * NODE_MAP["crop_depth_max"])
            map_colors = np.resize(map_colors, (len(world_map), 3))    # the copies' colours
            row["map_build_ms"] = 1000.0 * (time.perf_counter() - t0)
            row["map_source"] = "tiled copies of the fused map"
        t0 = time.perf_counter()
        crops = occupied_grid_crops(world_map, NODE_MAP["global_crop_size"],
                                    NODE_MAP["global_stride"], NODE_MAP["min_cloud_points"],
                                    NODE_MAP["global_max_crops"])
        row["search_grid_ms"] = 1000.0 * (time.perf_counter() - t0)
        row["search_grid_crops"] = len(crops)
        del crops
        # the node's per-map cell index, built once when the map arrives (Localizer.set_map)
        t0 = time.perf_counter()
        index = MapIndex(world_map)
        row["map_index_ms"] = 1000.0 * (time.perf_counter() - t0)
        row.update(map_points=int(len(world_map)), map_mb=world_map.nbytes / 2 ** 20)

    def cloud_of(i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """(registered cloud, its colours, its T_cam_from_cloud ground truth, crop ms)."""
        if world_map is None:
            o = data["offsets"]
            return (data["fragments"][o[i]:o[i + 1]], data["fragment_colors"][o[i]:o[i + 1]],
                    data["T_cam_from_fragment"][i], 0.0)
        t0 = time.perf_counter()
        T = data["T_cam_from_world"][i]
        idx = index.crop(T, data["K"][i], data["images"][i].shape[:2],
                         NODE_MAP["crop_depth_min"], NODE_MAP["crop_depth_max"],
                         NODE_MAP["crop_margin"])
        cloud = world_map[idx]
        return cloud, map_colors[idx], T, 1000.0 * (time.perf_counter() - t0)

    def crop_and_register(i: int):
        """Frame i's cloud (cropped from the map in map mode) registered as the node does it
        (with its colours, the view step first): the crop is timed too, as the node does it
        per frame."""
        cloud, colors, T_gt, crop_ms = cloud_of(i)
        # map mode: the crop's prior (here the truth) goes with it, as the node passes its
        # prediction, so the crop is registered in the camera's frame
        prior = None if world_map is None else T_gt
        res = reg.register(data["images"][i], data["K"][i], cloud, colors, prior=prior,
                           view_first=True)
        return res, cloud, T_gt, crop_ms

    runs, _, cpu = timed_calls(crop_and_register, len(names), case["warmup"], case["repeats"])
    totals, stages, sizes, records = [], [], [], []
    for k, (res, cloud, T_gt, crop_ms) in enumerate(runs):
        timings = dict(res.timings_ms)
        if world_map is not None:
            timings["crop"] = crop_ms
        totals.append(timings.pop("total") + crop_ms)
        stages.append(timings)
        sizes.append(len(cloud))
        if k < len(names):                  # the first pass is scored
            name = names[k]
            T_est = res.T_cam_from_cloud if res.registered else None
            records.append(evaluate_pair(name.split("/")[0], name, T_gt, cloud, T_est=T_est))
    cfg = reg.cfg
    row.update(
        frames=len(names), repeats=case["repeats"], total_ms=statistics.median(totals),
        total_p90_ms=float(np.percentile(totals, 90)), cpu_ms=statistics.median(cpu),
        stages_ms=stage_medians(stages),
        cloud_points=int(statistics.median(sizes)),
        peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        threads=torch.get_num_threads(), device=case["device"],
        blas_threads=int(os.environ.get("OPENBLAS_NUM_THREADS", "0")),
        registered=float(np.mean([r["registered"] for r in records])),
        rr=float(np.mean([r["RR"] for r in records])),
        rte_median_m=_median_or_none([r["RTE"] for r in records]),
        rre_median_deg=_median_or_none([r["RRE"] for r in records]),
        checkpoint=case["checkpoint"], loadavg=loadavg,
        settings={"image_size": list(cfg.image_size), "max_points": cfg.point.max_points,
                  "pnp_iterations": cfg.pnp.iterations, "pnp_refine": cfg.pnp.refine,
                  "pnp_guided": cfg.pnp.guided,
                  "pnp_global_hypothesis": cfg.pnp.global_hypothesis,
                  "view": cfg.view.enabled, "view_first": True,
                  **(NODE_MAP if world_map is not None else {})},
        view_poses=float(np.mean([r.pose_source == "view" for r, *_ in runs[:len(names)]])))
    return row


def _real_table(rows: list[dict]) -> str:
    head = (f"{'model':7} {'mode':8} {'map pts':>10} {'cloud':>6} {'n':>3} {'total':>7} "
            f"{'p90':>7} {'cpu':>7} {'crop':>6} {'pyr':>5} {'img':>5} {'pcd':>5} {'match':>5} "
            f"{'pnp':>5} {'glob':>5} {'guide':>5} {'verif':>5} {'view':>5} {'RR':>5} {'RSS MB':>7} "
            f"{'thr':>3} {'blas':>4}")
    lines = [head, "-" * len(head)]
    for r in rows:
        s = r["stages_ms"]
        img = s.get("image_backbone", 0) + s.get("phase", 0)
        match = s.get("coarse_matching", 0) + s.get("fine_matching", 0)
        map_pts = f"{r['map_points']:,}" if r["map_points"] else "-"
        lines.append(
            f"{r['model']:7} {r['mode']:8} {map_pts:>10} {r['cloud_points']:>6} "
            f"{r['frames'] * r['repeats']:>3} {r['total_ms']:>7.0f} {r['total_p90_ms']:>7.0f} "
            f"{r['cpu_ms']:>7.0f} {s.get('crop', 0):>6.0f} {s.get('point_pyramid', 0):>5.0f} "
            f"{img:>5.0f} {s.get('point_backbone', 0):>5.0f} {match:>5.0f} {s.get('pnp', 0):>5.0f} "
            f"{s.get('global', 0):>5.0f} {s.get('guided', 0):>5.0f} {s.get('verify', 0):>5.0f} "
            f"{s.get('view', 0):>5.0f} {100 * r['rr']:>4.0f}% {r['peak_rss_mb']:>7.0f} "
            f"{r['threads']:>3} {r['blas_threads'] or 'def':>4}")
    return "\n".join(lines)


def _map_table(rows: list[dict]) -> str:
    head = (f"{'model':7} {'blas':>4} {'map pts':>11} {'map MB':>7} {'build s':>8} "
            f"{'grid s':>7} {'crops':>5} {'index s':>7} {'crop ms':>8} {'frame ms':>9} "
            f"{'RSS MB':>7}")
    lines = [head, "-" * len(head)]
    for r in rows:
        if r["mode"] != "map":
            continue
        build = f"{r['map_build_ms'] / 1000:.2f}" if r["map_build_ms"] is not None else "fused"
        lines.append(
            f"{r['model']:7} {r['blas_threads'] or 'def':>4} {r['map_points']:>11,} "
            f"{r['map_mb']:>7.0f} {build:>8} "
            f"{r['search_grid_ms'] / 1000:>7.2f} {r['search_grid_crops']:>5} "
            f"{r['map_index_ms'] / 1000:>7.2f} "
            f"{r['stages_ms']['crop']:>8.0f} {r['total_ms']:>9.0f} {r['peak_rss_mb']:>7.0f}")
    return "\n".join(lines)


def main_real(args, parser: argparse.ArgumentParser) -> int:
    """The product benchmark (module docstring)."""
    root = Path(args.data)
    if not (root / args.scene).is_dir():
        parser.error(f"real frames not found: no '{args.scene}' under {root} (--data, --scene)")
    checkpoint = Path(args.checkpoint) if args.checkpoint else None
    if checkpoint is None:
        from a2si_core.registrar import DEFAULT_CHECKPOINT
        checkpoint = DEFAULT_CHECKPOINT
    if not checkpoint.is_file():
        parser.error(f"no checkpoint at {checkpoint}: the product benchmark needs trained weights")
    if args.image_stride < 1 or args.max_frames < 1 or min(args.blas_threads) < 0:
        parser.error("--image-stride and --max-frames must be >= 1, --blas-threads >= 0")
    if any(n < 0 for n in args.map_points):
        parser.error("--map-points must be >= 0 (0: the fused map itself)")
    env_start = list(os.getloadavg())
    with tempfile.TemporaryDirectory(prefix="a2si-bench-") as work:
        info = prepare_real_input(root, args.scene, args.frames, args.image_stride,
                                  args.max_frames, args.map_frames, Path(work))
        base = {"input": "real", "checkpoint": str(checkpoint), "device": args.device,
                "work_dir": work, "repeats": args.repeats, "warmup": args.warmup,
                "map_points": 0}
        cases = []
        for model in args.model:
            for blas in args.blas_threads:
                one = {**base, "model": model, "blas_threads": blas}
                cases.append({**one, "mode": "fragment"})
                if model == "shipped":      # the flow uses no weights: one row is enough
                    cases.append({**one, "mode": "flow", "data": str(root),
                                  "scene": args.scene, "frames": args.frames,
                                  "max_frames": args.max_frames, "node_map": NODE_MAP})
                for n in args.map_points:
                    cases.append({**one, "mode": "map", "map_points": n})
        rows = []
        try:
            for case in tqdm(cases, desc="a2si-bench", unit="case"):
                rows.append(subprocess_case(case, args.threads, case["blas_threads"]))
        except RuntimeError as exc:
            print(exc, file=sys.stderr)
            return 1
    env = {**env_info(), "loadavg_start": env_start, "loadavg_end": list(os.getloadavg())}
    for model in args.model:
        print(f"\n{model} model, real frames ({info['sequence']}, {len(info['frames'])} images), "
              f"median ms per frame (wall; cpu = process CPU time):")
        print(_real_table([r for r in rows if r["model"] == model and r["mode"] != "flow"]))
    flow_rows = [r for r in rows if r["mode"] == "flow"]
    if flow_rows:
        print(f"\nmap mode between registrations (optical flow, one frame in {FLOW_STRIDE} of "
              f"{args.frames}, anchored at the first image's true pose), ms per image:")
        print(flow_table(flow_rows))
    print(f"\nmap sizes (real map {info['map']['points']:,} points fused from frames "
          f"{info['map']['frames']} in {info['map']['build_ms'] / 1000:.1f} s; larger maps are "
          f"tiled copies of it):")
    print(_map_table(rows))
    print(f"load average at start {env_start}, at end {env['loadavg_end']} "
          f"on {env['cores']} cores")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"results": rows, "map": info["map"], "frames": info["frames"],
                       "sequence": info["sequence"], "env": env}, f, indent=2)
    return 0


