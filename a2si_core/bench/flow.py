"""The ``flow`` rows of ``a2si-bench --input real``: map-mode optical-flow tracking
(``a2si_core.map_flow``) on consecutive real frames, the node's per-image cost between
registrations.

Images: every ``FLOW_STRIDE``-th frame of ``--frames`` (10 Hz at 7-Scenes' 30 Hz, the rate the
map-mode figures use), against the bench's fused map. The tracks are anchored at the first
image's true pose (a registration's cost is the ``map`` row's), then each image is followed
as the node follows it: the flow's PnP seeded with the last pose, new tracks at image corners
when fewer than ``min_tracks`` remain (its crop timed with it), a registration only when the
flow gives no pose (counted, and anchored at the truth again, so the row times the flow
alone). Checks are off: they are registrations on the node's worker thread. One image in
the alignment interval is aligned to the map's colours (``a2si_core.map_alignment``), as the
node does on its worker thread: timed apart (``alignment_ms``, median per alignment, and the
share aligned), not in ``total_ms``. ``rr`` here is the share within 10 cm RMSE from a true
anchor, an upper bound of the product's.
"""
from __future__ import annotations

import resource
import statistics
import time
from pathlib import Path

import os

import numpy as np
import torch

from a2si_core.bench.cases import frame_slice, one_sequence
from a2si_core.flow_tracking import FlowConfig, to_gray
from a2si_core.geometry import invert_transform
from a2si_core.localization import MapIndex
from a2si_core.map_alignment import AlignConfig
from a2si_core.map_flow import MapFlow
from a2si_core.metrics import evaluate_pair

FLOW_STRIDE = 3


def run_flow_case(case: dict) -> dict:
    """One ``flow`` case in this process (a subprocess of ``main``)."""
    node_map = case["node_map"]

    world_map = np.load(Path(case["work_dir"]) / "map.npy").astype(np.float64)
    map_colors = np.load(Path(case["work_dir"]) / "map_colors.npy")
    index = MapIndex(world_map)
    seq = one_sequence(Path(case["data"]), case["scene"], frame_slice(case["frames"]))
    frames = seq.frames[::FLOW_STRIDE][:case["max_frames"]]
    images = [to_gray(f.load_color()) for f in frames]
    truth = [invert_transform(f.T_world_from_cam) for f in frames]

    def crop_idx(T, K, shape):
        return index.crop(T, K, shape, node_map["crop_depth_min"], node_map["crop_depth_max"],
                          node_map["crop_margin"])

    def crop(T, K, shape):
        return world_map[crop_idx(T, K, shape)]

    flow = MapFlow(None, FlowConfig(enabled=True, check_interval=0),
                   align_cfg=AlignConfig(enabled=True))
    totals, stages, records, lost, align_ms, aligned = [], [], [], 0, [], []
    for rep in range(case["warmup"] + case["repeats"]):
        flow.anchor(images[0], frames[0].K, truth[0], np.zeros((0, 3)),
                    crop(truth[0], frames[0].K, images[0].shape))
        T_last = truth[0]
        for i in range(1, len(frames)):
            K, shape = frames[i].K, images[i].shape
            t0 = time.perf_counter()
            res, T_flow = flow.track(images[i], K, T_last)
            t1 = time.perf_counter()
            crop_ms = tracks_ms = 0.0
            if res is not None and flow.needs_tracks:
                points = crop(T_flow, K, shape)
                t2 = time.perf_counter()
                flow.add_tracks(images[i], K, T_flow, points)
                crop_ms, tracks_ms = 1000.0 * (t2 - t1), 1000.0 * (time.perf_counter() - t2)
            flow_ms = 1000.0 * (t1 - t0)
            if res is not None and flow.align_due():
                idx = crop_idx(res.T_cam_from_cloud, K, shape)
                t3 = time.perf_counter()
                flow.start_alignment(images[i], K, T_flow, res.T_cam_from_cloud,
                                     (world_map[idx], map_colors[idx]))
                note, _ = flow.collect(0)
                if rep >= case["warmup"]:
                    align_ms.append(1000.0 * (time.perf_counter() - t3))
                    aligned.append(note.startswith("; aligned"))
                res.T_cam_from_cloud = T_flow @ flow.D
            if rep < case["warmup"]:
                continue
            totals.append(flow_ms + crop_ms + tracks_ms)
            stages.append({"flow": flow_ms, "crop": crop_ms, "add_tracks": tracks_ms})
            if rep == case["warmup"]:        # the first timed pass is scored
                name = f"{seq.scene}/{seq.name}/frame-{frames[i].index:06d}"
                T_est = None if res is None else res.T_cam_from_cloud
                records.append(evaluate_pair(seq.scene, name, truth[i], crop(truth[i], K, shape),
                                             T_est=T_est))
            if res is None:
                lost += rep == case["warmup"]
                flow.anchor(images[i], K, truth[i], np.zeros((0, 3)), crop(truth[i], K, shape))
                T_last = truth[i]
            else:
                T_last = res.T_cam_from_cloud
    return {"model": case["model"], "input": "real", "mode": "flow",
            "map_points": int(len(world_map)), "map_source": "fused", "frames": len(records),
            "repeats": case["repeats"], "total_ms": statistics.median(totals),
            "total_p90_ms": float(np.percentile(totals, 90)), "cpu_ms": None,
            "stages_ms": {k: statistics.median(s[k] for s in stages) for k in stages[0]},
            "cloud_points": None, "lost": lost,
            "alignment_ms": statistics.median(align_ms) if align_ms else None,
            "aligned": float(np.mean(aligned)) if aligned else None,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "threads": torch.get_num_threads(), "device": "cpu",
            "blas_threads": int(os.environ.get("OPENBLAS_NUM_THREADS", "0")),
            "registered": float(np.mean([r["registered"] for r in records])),
            "rr": float(np.mean([r["RR"] for r in records])),
            "settings": {"frame_stride": FLOW_STRIDE, **node_map}}


def flow_table(rows: list[dict]) -> str:
    """The flow rows as printed (median / p90 ms per image and the stages)."""
    head = (f"{'model':7} {'map pts':>10} {'n':>4} {'total':>6} {'p90':>6} {'flow':>6} "
            f"{'crop':>6} {'tracks':>6} {'lost':>4} {'RR':>5} {'RSS MB':>7} {'align':>6} "
            f"{'aligned':>7}")
    lines = [head, "-" * len(head)]
    for r in rows:
        s = r["stages_ms"]
        lines.append(f"{r['model']:7} {r['map_points']:>10,} {r['frames'] * r['repeats']:>4} "
                     f"{r['total_ms']:>6.1f} {r['total_p90_ms']:>6.1f} {s['flow']:>6.1f} "
                     f"{s['crop']:>6.1f} {s['add_tracks']:>6.1f} {r['lost']:>4} "
                     f"{100 * r['rr']:>4.0f}% {r['peak_rss_mb']:>7.0f} "
                     + ("     -       -" if r["alignment_ms"] is None else
                        f"{r['alignment_ms']:>6.1f} {100 * r['aligned']:>6.0f}%"))
    return "\n".join(lines)
