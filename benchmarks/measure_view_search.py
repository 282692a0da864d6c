"""Measure the global view search on a map bag (a2si_core/view_search.py, view_index.py).

Not a test (a measurement, kept out of tests/): prints, as one JSON object, what the view
index costs once per map and camera (viewpoints chosen, views kept, seconds, MB) and what a
search costs per image (retrieval, then the PnP hypotheses), with how far the best
hypothesis lies from the bag's ground truth (a hypothesis is a seed: the node then registers
the image there and the acceptance gate judges it). Run it alone, one torch thread:

    .venv/bin/python benchmarks/measure_view_search.py BAG --every 10

BAG: a map bag of ``a2si-bag-convert --clouds map`` (z-up map with colours).
"""
from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time

import torch
from tqdm import tqdm


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("bag")
    p.add_argument("--every", type=int, default=10, help="search every N-th image")
    p.add_argument("--max-views", type=int, default=None, help="view_search_max_views")
    p.add_argument("--workers", type=int, default=2, help="index threads (the node's: 2)")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    from bags.replay import inspect_bag, read_frames
    from a2si_core.config import ViewMatchConfig
    from a2si_core.localization import MapIndex, far_outliers, map_content_hash, pose_jump
    from a2si_core.view_index import ViewIndex
    from a2si_core.view_matching import ViewMatcher
    from a2si_core.view_search import ViewSearchConfig, candidate_viewpoints

    info = inspect_bag(a.bag)
    if info.clouds != "map":
        print(f"{a.bag} is not a map bag", file=sys.stderr)
        return 2
    frames = list(read_frames(a.bag, info))
    if frames[0].colors is None:
        print(f"{a.bag}: the map has no colours (the view search needs them)", file=sys.stderr)
        return 2
    keep = ~far_outliers(frames[0].points)
    points, colors = frames[0].points[keep], frames[0].colors[keep]
    K, size = frames[0].K, frames[0].image.shape[:2]
    cfg = ViewSearchConfig() if a.max_views is None else ViewSearchConfig(max_views=a.max_views)
    matcher = ViewMatcher(ViewMatchConfig(enabled=True))
    matcher.keypoints()                                   # loading is not the index's cost
    t0 = time.perf_counter()
    viewpoints = candidate_viewpoints(points, K, size, cfg)
    choose_s = time.perf_counter() - t0
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t0 = time.perf_counter()
    bar = tqdm(total=len(viewpoints), desc="indexing", unit="view")
    index = ViewIndex.build(points, colors, K, size, matcher, cfg, map_content_hash(points),
                            map_index=MapIndex(points),
                            progress=lambda done, total: bar.update(done - bar.n),
                            workers=a.workers)
    bar.close()
    build_s = time.perf_counter() - t0
    mb = (index.descriptors.nbytes + index.points.nbytes) / 2 ** 20
    searches = []
    for f in tqdm(frames[::a.every], desc="searching", unit="img"):
        t0 = time.perf_counter()
        features = matcher.image_features(f.image)
        hypotheses = index.retrieve(features.keypoints, features.descriptors, f.K)
        ms = 1000 * (time.perf_counter() - t0)
        error = None
        if hypotheses and f.T_cam_from_cloud_gt is not None:
            error = pose_jump(hypotheses[0].T_cam_from_map, f.T_cam_from_cloud_gt)
        searches.append({"ms": round(ms, 1), "hypotheses": len(hypotheses),
                         "best_error_m_deg": None if error is None else
                         [round(error[0], 3), round(error[1], 2)]})
    near = [s for s in searches if s["best_error_m_deg"] and s["best_error_m_deg"][0] < 0.3]
    print(json.dumps({
        "bag": a.bag, "map_points": int(len(points)), "image_size": list(size),
        "workers": a.workers,
        "viewpoints_chosen": len(viewpoints), "choose_s": round(choose_s, 1),
        "views_kept": index.num_views, "build_s": round(build_s, 1),
        "index_mb": round(mb, 1),
        "peak_rss_mb": round(max(rss0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)),
        "search_ms_median": statistics.median(s["ms"] for s in searches) if searches else None,
        "searches": len(searches),
        "best_hypothesis_within_0.3m": len(near),
        "per_image": searches}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
