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
  registered against ``localization.frustum_mask``'s crop at the ground-truth pose as the
  prior, with the node's crop settings (``NODE_MAP``);
- map sizes (``--map-points``, default 0 = the fused map itself, 1 M, 5 M, 20 M): the real
  map enlarged synthetically by tiling translated copies of it side by side,
  ``2 x crop_depth_max`` apart, so that the crop (and so the registration input) is the real
  map's whatever the size and only what scales with the map shows: map build, the
  global-search grid (``search_grid.occupied_grid_crops``), the per-frame crop, memory.

``--blas-threads N ...`` runs every case once per value with numpy's BLAS / OpenMP pools
capped at N threads (0: the libraries' default, as the node runs today; what the default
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
search_grid_ms, search_grid_crops, map_mb, peak_rss_mb, threads (torch), blas_threads (the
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
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

DEFAULT_POINTS = (5000, 10000, 20000, 40000)
DEFAULT_TOKENS = (500, 1000, 2000, 4000, 8000)
INPUT_IMAGE = (480, 640)

SHARED_DATA = Path(os.environ.get("A2SI_SHARED_DATA",
                                  Path(__file__).resolve().parents[2] / "shared" / "data"))
DEFAULT_FRAMES = "450:600"          # redkitchen's validation tail (the model card's held-out frames)
DEFAULT_MAP_FRAMES = "0:600"        # every stored frame: the map a user would build of the room
DEFAULT_MAP_POINTS = (0, 1_000_000, 5_000_000, 20_000_000)   # 0: the fused map itself
# The node's map-mode defaults (config/register_node.yaml; tests/test_bench.py checks that
# they agree with a2si_ros.register_node.PARAMETERS). a2si_core imports no ROS, so they are
# repeated here rather than read from the node.
NODE_MAP = {"crop_depth_min": 0.1, "crop_depth_max": 6.0, "crop_margin": 0.25,
            "global_crop_size": 4.0, "global_stride": 2.0, "min_cloud_points": 50,
            "global_max_crops": 50}


def synthetic_scene(num_points: int, size: tuple[int, int] = INPUT_IMAGE, seed: int = 0):
    """A textured room seen by a pinhole camera: (image HxWx3 uint8, K, cloud (N,3) float32).

    Back wall z=4, floor y=1.2, a 1 m box; pixels are ray-cast for the image, and the cloud is
    ``num_points`` random pixels' surface points moved into an arbitrary cloud frame.
    """
    h, w = size
    rng = np.random.default_rng(seed)
    f = 0.9 * w
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    vs, us = np.mgrid[0:h, 0:w]
    rays = np.stack([(us - K[0, 2]) / f, (vs - K[1, 2]) / f, np.ones((h, w))], axis=-1)
    t = 4.0 / rays[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.minimum(t, np.where(rays[..., 1] > 0, 1.2 / rays[..., 1], np.inf))
        t_box = np.where(rays[..., 2] > 0, 2.5 / rays[..., 2], np.inf)        # box front z=2.5
    hit_box = t_box[..., None] * rays
    in_box = (np.abs(hit_box[..., 0] + 0.5) < 0.5) & (hit_box[..., 1] > 0.2) & (hit_box[..., 1] < 1.2)
    t = np.where(in_box & (t_box < t), t_box, t)
    hits = rays * t[..., None]
    x, y, z = hits[..., 0], hits[..., 1], hits[..., 2]
    tex = (np.floor(x / 0.25) + np.floor(y / 0.25) + np.floor(z / 0.25)) % 2
    gray = 50 + 110 * tex + 45 * np.sin(9 * x + 3 * y) * np.cos(6 * z) + rng.normal(0, 4, (h, w))
    image = np.repeat(np.clip(gray, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    pick = rng.integers(0, h * w, num_points)
    cam = hits.reshape(-1, 3)[pick] + rng.normal(0, 0.003, (num_points, 3))
    angle = 0.4
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    cloud = (cam - [0.3, 0.1, 2.0]) @ R.T
    return image, K, cloud.astype(np.float32)


def _config(preset: str, variant: str, image: tuple[int, int] | None):
    import dataclasses

    from a2si_core.config import make_config
    cfg = make_config(preset, variant)
    if image is not None:
        cfg = dataclasses.replace(cfg, image_size=tuple(image))
    return cfg


def _timed_calls(call, count: int, warmup: int, repeats: int, sync=None
                 ) -> tuple[list, list[float], list[float]]:
    """The benchmarks' one timing loop: ``call(0)`` ``warmup`` times, then ``repeats`` passes
    of ``call(i)`` for i in 0..count-1. Returns what the timed calls returned, their wall and
    their CPU (process) milliseconds, call by call, pass by pass. ``sync`` (e.g.
    ``torch.cuda.synchronize``) runs before and after each timed call, so queued device work
    is not counted to the wrong call."""
    for _ in range(warmup):
        call(0)
    results, wall, cpu = [], [], []
    for _ in range(repeats):
        for i in range(count):
            if sync is not None:
                sync()
            t0, c0 = time.perf_counter(), time.process_time()
            results.append(call(i))
            if sync is not None:
                sync()
            wall.append(1000.0 * (time.perf_counter() - t0))
            cpu.append(1000.0 * (time.process_time() - c0))
    return results, wall, cpu


def _stage_medians(timings: list[dict]) -> dict[str, float]:
    """Per stage, the median over runs of its ``timings_ms`` (0 for a run without it)."""
    keys = sorted({k for st in timings for k in st})
    return {k: statistics.median(st.get(k, 0.0) for st in timings) for k in keys}


def run_case(case: dict) -> dict:
    """One end-to-end case in this process (called in a fresh subprocess by ``main``)."""
    from a2si_core.registrar import Registrar

    cfg = _config(case["preset"], case["variant"], case.get("image"))
    reg = Registrar.from_config(cfg, device=case["device"])
    image, K, cloud = synthetic_scene(case["points"])
    runs, _, cpu = _timed_calls(lambda _: reg.register(image, K, cloud), 1, case["warmup"],
                                case["repeats"])
    median = _stage_medians([r.timings_ms for r in runs])
    from a2si_core.model.a2si import prepare_inputs
    inputs = prepare_inputs(image, K, cloud, cfg)
    patches_image = sum(gh * gw for gh, gw in cfg.interaction.image_levels)
    superpoints = int(inputs.pyramid.points[-1].shape[0])
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    row = {
        "preset": case["preset"], "variant": case["variant"], "device": case["device"],
        "points": case["points"], "points_fine": int(inputs.pyramid.points[cfg.point.fine_stage].shape[0]),
        "superpoints": superpoints, "patches_image": patches_image,
        "patches_total": patches_image + superpoints,
        "image": list(cfg.image_size), "input_image": list(image.shape[:2]),
        "total_ms": median.pop("total"), "cpu_ms": statistics.median(cpu), "stages_ms": median,
        "coarse_interaction_ms": median.get("agents", 0.0) + median.get("interaction", 0.0),
        "peak_rss_mb": peak, "params": sum(p.numel() for p in reg.model.parameters()),
        "repeats": case["repeats"], "correspondences": len(runs[-1].pixels),
        "model": "random", "input": "synthetic", "mode": "fragment",
        "threads": torch.get_num_threads(),
    }
    if case["device"].startswith("cuda"):
        row["peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2 ** 20
    return row


def interaction_scaling(preset: str, device: str, tokens: tuple[int, ...], repeats: int) -> list[dict]:
    """Coarse interaction alone: M1 transformer vs M8 agents + RAI at several token counts."""
    from a2si_core.model.a2si import A2SI

    rows = []
    for variant in ("M1", "M8"):
        model = A2SI(_config(preset, variant, None)).to(device).eval()
        d = model.cfg.interaction.d_model
        for n in tokens:
            img = torch.randn(n // 2, d, device=device)
            pcd = torch.randn(n - n // 2, d, device=device)

            def step():
                if model.agents is not None:
                    agents, bias, _ = model.agents(img, pcd)
                    return model.interaction(img, pcd, agents, bias)
                return model.interaction(img, pcd)

            with torch.no_grad():
                _, times, cpu = _timed_calls(
                    lambda _: step(), 1, 1, repeats,
                    sync=torch.cuda.synchronize if device.startswith("cuda") else None)
            rows.append({"variant": variant, "device": device, "preset": preset, "d_model": d,
                         "tokens": n, "ms": statistics.median(times),
                         "cpu_ms": statistics.median(cpu)})
    return rows


def _slope(rows: list[dict], variant: str, key: str) -> float:
    """Least-squares slope of log(time) vs log(tokens): ~1 linear, ~2 quadratic."""
    pts = [(np.log(r["tokens"]), np.log(r[key])) for r in rows if r["variant"] == variant]
    x, y = np.array(pts).T
    return float(np.polyfit(x, y, 1)[0])


def _parse_image(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"image size must be HxW, got '{text}'") from exc
    return h, w


def _table(rows: list[dict]) -> str:
    head = (f"{'preset':6} {'var':3} {'dev':4} {'points':>6} {'fine':>5} {'sp':>4} {'image':>8} "
            f"{'total':>8} {'cpu':>7} {'prep':>6} {'pyr':>6} {'img':>6} {'phase':>6} {'pcd':>6} {'coarse':>6} "
            f"{'match':>6} {'pnp':>5} {'rss MB':>7} {'params':>9}")
    lines = [head, "-" * len(head)]
    for r in rows:
        s = r["stages_ms"]
        match = s.get("coarse_matching", 0) + s.get("fine_matching", 0)
        lines.append(
            f"{r['preset']:6} {r['variant']:3} {r['device'][:4]:4} {r['points']:>6} "
            f"{r['points_fine']:>5} {r['superpoints']:>4} {'x'.join(map(str, r['image'])):>8} "
            f"{r['total_ms']:>8.1f} {r['cpu_ms']:>7.1f} {s.get('preprocess', 0):>6.1f} "
            f"{s.get('point_pyramid', 0):>6.1f} {s.get('image_backbone', 0):>6.1f} "
            f"{s.get('phase', 0):>6.1f} {s.get('point_backbone', 0):>6.1f} "
            f"{r['coarse_interaction_ms']:>6.1f} {match:>6.1f} {s.get('pnp', 0):>5.1f} "
            f"{r['peak_rss_mb']:>7.0f} {r['params']:>9,}")
    return "\n".join(lines)


def _scaling_table(rows: list[dict], slopes: dict[str, float], key: str) -> str:
    tokens = sorted({r["tokens"] for r in rows})
    lines = [f"{'tokens':>10} " + " ".join(f"{t:>8}" for t in tokens) + "   slope"]
    for variant in ("M1", "M8"):
        ms = {r["tokens"]: r[key] for r in rows if r["variant"] == variant}
        lines.append(f"{variant + ' ' + key:>10} " + " ".join(f"{ms[t]:>8.1f}" for t in tokens)
                     + f"   {slopes[variant]:.2f}")
    return "\n".join(lines)


# ------------------------------------------------------------------------ real input
def _frame_slice(text: str) -> slice:
    from a2si_core.data.readers import parse_frame_range
    return parse_frame_range(text)


def _one_sequence(root: Path, scene: str, frames: slice):
    from a2si_core.data.readers import open_reader
    seqs = [s for s in open_reader("7scenes", root, scenes=[scene], frames=frames).sequences()
            if s.frames]
    if not seqs:
        raise ValueError(f"no 7-Scenes frames {frames.start}:{frames.stop} of '{scene}' "
                         f"under {root}")
    return seqs[0]


def prepare_real_input(root: Path, scene: str, frames: str, image_stride: int, max_frames: int,
                       map_frames: str, out_dir: Path) -> dict:
    """Fuse the fragments and the map once, for every case's subprocess.

    Writes ``out_dir/frames.npz`` (images (F,H,W,3) uint8, K (F,3,3), T_cam_from_world (F,4,4),
    T_cam_from_fragment (F,4,4), fragment points concatenated (sum N_f,3) float32 with their
    offsets (F+1,), names) and ``out_dir/map.npy`` ((N,3) float32, world frame).
    Images: positions 0, ``image_stride``, ... of the ``frames`` selection (the first
    ``max_frames``), each with the fragment of its own 25-frame window (as
    ``a2si-bag-convert`` pairs them). ``build_ms`` is the map's fusion time, whether its
    windows were fused for it or for the fragments.
    Returns {frames, map: {frames, points, build_ms}, sequence}.
    """
    from a2si_core.data.fragments import (FRAGMENT_FRAMES, VOXEL_SIZE, fragment_windows,
                                          fuse_fragment, voxel_downsample)
    from a2si_core.geometry import invert_transform, transform_points

    seq = _one_sequence(root, scene, _frame_slice(frames))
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
            fused[key] = (fuse_fragment(window), 1000.0 * (time.perf_counter() - t0))
        return fused[key]

    images, Ks, T_world, T_frag, clouds, names = [], [], [], [], [], []
    for window, frame in tqdm(picked, desc="bench: fragments", unit="image"):
        frag = fuse(window)[0]
        images.append(frame.load_color())
        Ks.append(frame.K)
        T_world.append(invert_transform(frame.T_world_from_cam))
        T_frag.append(invert_transform(frame.T_world_from_cam) @ frag.T_world_from_fragment)
        clouds.append(frag.points)
        names.append(f"{seq.scene}/{seq.name}/frame-{frame.index:06d}")
    np.savez(out_dir / "frames.npz", images=np.stack(images), K=np.stack(Ks),
             T_cam_from_world=np.stack(T_world), T_cam_from_fragment=np.stack(T_frag),
             fragments=np.concatenate(clouds),
             offsets=np.cumsum([0] + [len(c) for c in clouds]), names=np.array(names))

    map_seq = _one_sequence(root, scene, _frame_slice(map_frames))
    chunks = [map_seq.frames[i:i + FRAGMENT_FRAMES]
              for i in range(0, len(map_seq.frames), FRAGMENT_FRAMES)]
    parts, build_ms = [], 0.0
    for chunk in tqdm(chunks, desc="bench: map", unit="window"):
        frag, ms = fuse(chunk)
        t0 = time.perf_counter()
        parts.append(transform_points(frag.T_world_from_fragment, frag.points.astype(np.float64)))
        build_ms += ms + 1000.0 * (time.perf_counter() - t0)
    t0 = time.perf_counter()
    world_map = voxel_downsample(np.concatenate(parts), VOXEL_SIZE)
    build_ms += 1000.0 * (time.perf_counter() - t0)
    np.save(out_dir / "map.npy", world_map)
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
    from a2si_core.localization import frustum_mask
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
           "search_grid_ms": None, "search_grid_crops": None, "map_mb": None}
    world_map = None
    if case["mode"] == "map":
        world_map = np.load(work / "map.npy")
        row["map_source"] = "fused"
        if case["map_points"]:
            t0 = time.perf_counter()
            world_map = tile_map(world_map, case["map_points"], 2 * NODE_MAP["crop_depth_max"])
            row["map_build_ms"] = 1000.0 * (time.perf_counter() - t0)
            row["map_source"] = "tiled copies of the fused map"
        t0 = time.perf_counter()
        crops = occupied_grid_crops(world_map, NODE_MAP["global_crop_size"],
                                    NODE_MAP["global_stride"], NODE_MAP["min_cloud_points"],
                                    NODE_MAP["global_max_crops"])
        row["search_grid_ms"] = 1000.0 * (time.perf_counter() - t0)
        row["search_grid_crops"] = len(crops)
        del crops
        row.update(map_points=int(len(world_map)), map_mb=world_map.nbytes / 2 ** 20)

    def cloud_of(i: int) -> tuple[np.ndarray, np.ndarray, float]:
        """(registered cloud, its T_cam_from_cloud ground truth, crop ms)."""
        if world_map is None:
            o = data["offsets"]
            return data["fragments"][o[i]:o[i + 1]], data["T_cam_from_fragment"][i], 0.0
        t0 = time.perf_counter()
        T = data["T_cam_from_world"][i]
        mask = frustum_mask(world_map, T, data["K"][i], data["images"][i].shape[:2],
                            NODE_MAP["crop_depth_min"], NODE_MAP["crop_depth_max"],
                            NODE_MAP["crop_margin"])
        cloud = world_map[mask]
        return cloud, T, 1000.0 * (time.perf_counter() - t0)

    def crop_and_register(i: int):
        """Frame i's cloud (cropped from the map in map mode) registered: the crop is timed too,
        as the node does it per frame."""
        cloud, T_gt, crop_ms = cloud_of(i)
        return reg.register(data["images"][i], data["K"][i], cloud), cloud, T_gt, crop_ms

    runs, _, cpu = _timed_calls(crop_and_register, len(names), case["warmup"], case["repeats"])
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
        stages_ms=_stage_medians(stages),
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
                  "pnp_guided": cfg.pnp.guided, **(NODE_MAP if world_map is not None else {})})
    return row


def _real_table(rows: list[dict]) -> str:
    head = (f"{'model':7} {'mode':8} {'map pts':>10} {'cloud':>6} {'n':>3} {'total':>7} "
            f"{'p90':>7} {'cpu':>7} {'crop':>6} {'pyr':>5} {'img':>5} {'pcd':>5} {'match':>5} "
            f"{'pnp':>5} {'guide':>5} {'RR':>5} {'RSS MB':>7} {'thr':>3} {'blas':>4}")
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
            f"{s.get('guided', 0):>5.0f} {100 * r['rr']:>4.0f}% {r['peak_rss_mb']:>7.0f} "
            f"{r['threads']:>3} {r['blas_threads'] or 'def':>4}")
    return "\n".join(lines)


def _map_table(rows: list[dict]) -> str:
    head = (f"{'model':7} {'blas':>4} {'map pts':>11} {'map MB':>7} {'build s':>8} "
            f"{'grid s':>7} {'crops':>5} {'crop ms':>8} {'frame ms':>9} {'RSS MB':>7}")
    lines = [head, "-" * len(head)]
    for r in rows:
        if r["mode"] != "map":
            continue
        build = f"{r['map_build_ms'] / 1000:.2f}" if r["map_build_ms"] is not None else "fused"
        lines.append(
            f"{r['model']:7} {r['blas_threads'] or 'def':>4} {r['map_points']:>11,} "
            f"{r['map_mb']:>7.0f} {build:>8} "
            f"{r['search_grid_ms'] / 1000:>7.2f} {r['search_grid_crops']:>5} "
            f"{r['stages_ms']['crop']:>8.0f} {r['total_ms']:>9.0f} {r['peak_rss_mb']:>7.0f}")
    return "\n".join(lines)


# the BLAS / OpenMP pools numpy, scipy and OpenCV's dependencies read at start-up
_POOL_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _subprocess_case(case: dict, threads: int, blas_threads: int = 0) -> dict:
    """Run one case in a fresh interpreter (its own peak RSS); raises with its stderr.
    ``blas_threads`` > 0 caps numpy's BLAS and OpenMP pools there (0: the libraries' own
    choice, as the node runs)."""
    cmd = [sys.executable, "-m", "a2si_core.bench", "--case", json.dumps(case)]
    if threads:
        cmd += ["--threads", str(threads)]
    env = dict(os.environ)
    if blas_threads:
        env.update({v: str(blas_threads) for v in _POOL_VARIABLES})
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"case {case} failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _env() -> dict:
    return {"torch": torch.__version__, "threads": torch.get_num_threads(),
            "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
            "nice": os.nice(0), "loadavg_1m": os.getloadavg()[0]}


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
                for n in args.map_points:
                    cases.append({**one, "mode": "map", "map_points": n})
        rows = []
        try:
            for case in tqdm(cases, desc="a2si-bench", unit="case"):
                rows.append(_subprocess_case(case, args.threads, case["blas_threads"]))
        except RuntimeError as exc:
            print(exc, file=sys.stderr)
            return 1
    env = {**_env(), "loadavg_start": env_start, "loadavg_end": list(os.getloadavg())}
    for model in args.model:
        print(f"\n{model} model, real frames ({info['sequence']}, {len(info['frames'])} images), "
              f"median ms per frame (wall; cpu = process CPU time):")
        print(_real_table([r for r in rows if r["model"] == model]))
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


def main_synthetic(args, parser: argparse.ArgumentParser) -> int:
    """Random weights on the synthetic room (module docstring)."""
    from a2si_core.config import PRESETS, VARIANTS
    for p in args.preset:
        if p not in PRESETS:
            parser.error(f"unknown preset '{p}'")
    for v in args.variant:
        if v not in VARIANTS:
            parser.error(f"unknown variant '{v}'")

    cases = []
    mid = sorted(args.points)[len(args.points) // 2]
    for preset in args.preset:
        for variant in args.variant:
            for n in args.points:
                cases.append({"preset": preset, "variant": variant, "points": n, "image": None})
            for size in args.image:
                cases.append({"preset": preset, "variant": variant, "points": mid, "image": size})
    rows = []
    try:
        for case in tqdm(cases, desc="a2si-bench", unit="case"):
            case.update(input="synthetic", device=args.device, repeats=args.repeats,
                        warmup=args.warmup)
            rows.append(_subprocess_case(case, args.threads))
    except RuntimeError as exc:
        print(exc, file=sys.stderr)
        return 1
    print(_table(rows))

    scaling, slopes = [], {}
    if args.tokens:
        scaling = interaction_scaling(args.preset[0], args.device, tuple(args.tokens), args.repeats)
        # CPU: process time measures the work whatever else runs on the machine; CUDA: wall.
        key = "ms" if args.device.startswith("cuda") else "cpu_ms"
        slopes = {v: _slope(scaling, v, key) for v in ("M1", "M8")}
        print(f"\ncoarse interaction alone ({args.preset[0]} preset, {args.device}), "
              f"tokens = image patches + superpoints, slope of log time vs log tokens:")
        print(_scaling_table(scaling, slopes, key))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"results": rows, "interaction_scaling": scaling, "slopes": slopes,
                       "slope_time": key if args.tokens else None,
                       "env": _env()}, f, indent=2)
    return 0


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
    syn.add_argument("--image", nargs="*", type=_parse_image, default=[],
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
        print(json.dumps(run_real_case(case) if case["input"] == "real" else run_case(case)))
        return 0
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error("CUDA requested but torch.cuda.is_available() is False")
    if args.input == "real":
        return main_real(args, parser)
    if args.model != ["random"]:
        parser.error("the synthetic sweep builds presets and variants with random weights: "
                     "benchmark the shipped model with --input real")
    return main_synthetic(args, parser)


if __name__ == "__main__":
    sys.exit(main())
