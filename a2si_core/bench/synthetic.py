"""``a2si-bench --model random --input synthetic``: random weights on a synthetic textured room,
every preset x variant x cloud size (and extra network image sizes), then the coarse
interaction alone at several token counts (M1 quadratic, M8 linear)."""
from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys

import numpy as np
import torch
from tqdm import tqdm

from a2si_core.bench.cases import env_info, stage_medians, subprocess_case, timed_calls

DEFAULT_POINTS = (5000, 10000, 20000, 40000)
DEFAULT_TOKENS = (500, 1000, 2000, 4000, 8000)
INPUT_IMAGE = (480, 640)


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


def run_case(case: dict) -> dict:
    """One end-to-end case in this process (called in a fresh subprocess by ``main``)."""
    from a2si_core.registrar import Registrar

    cfg = _config(case["preset"], case["variant"], case.get("image"))
    reg = Registrar.from_config(cfg, device=case["device"])
    image, K, cloud = synthetic_scene(case["points"])
    runs, _, cpu = timed_calls(lambda _: reg.register(image, K, cloud), 1, case["warmup"],
                                case["repeats"])
    median = stage_medians([r.timings_ms for r in runs])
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
                _, times, cpu = timed_calls(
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


def parse_image(text: str) -> tuple[int, int]:
    """'HxW' -> (H, W), for argparse (a bad size is its error message)."""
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
            rows.append(subprocess_case(case, args.threads))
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
                       "env": env_info()}, f, indent=2)
    return 0


