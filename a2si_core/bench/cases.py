"""What every ``a2si-bench`` case shares: the timing loop, per-stage medians, running a case in
its own interpreter (its own peak RSS), the machine description written with the rows, and
the real frames' selection."""
from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

# the BLAS / OpenMP pools numpy, scipy and OpenCV's dependencies read at start-up
POOL_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def timed_calls(call, count: int, warmup: int, repeats: int, sync=None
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


def stage_medians(timings: list[dict]) -> dict[str, float]:
    """Per stage, the median over runs of its ``timings_ms`` (0 for a run without it)."""
    keys = sorted({k for st in timings for k in st})
    return {k: statistics.median(st.get(k, 0.0) for st in timings) for k in keys}


def subprocess_case(case: dict, threads: int, blas_threads: int = 0) -> dict:
    """Run one case in a fresh interpreter (its own peak RSS); raises with its stderr.
    ``blas_threads`` > 0 caps numpy's BLAS and OpenMP pools there (0: the libraries' own
    choice, as the node runs)."""
    cmd = [sys.executable, "-m", "a2si_core.bench", "--case", json.dumps(case)]
    if threads:
        cmd += ["--threads", str(threads)]
    env = dict(os.environ)
    if blas_threads:
        env.update({v: str(blas_threads) for v in POOL_VARIABLES})
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"case {case} failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def env_info() -> dict:
    """The machine and process a run measured on (torch, threads, CPU, cores, nice, load)."""
    return {"torch": torch.__version__, "threads": torch.get_num_threads(),
            "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
            "nice": os.nice(0), "loadavg_1m": os.getloadavg()[0]}


def frame_slice(text: str) -> slice:
    """``START:END`` as a slice of frame numbers."""
    from a2si_core.data.readers import parse_frame_range
    return parse_frame_range(text)


def one_sequence(root: Path, scene: str, frames: slice):
    """The first 7-Scenes sequence of ``scene`` with frames in ``frames``."""
    from a2si_core.data.readers import open_reader
    seqs = [s for s in open_reader("7scenes", root, scenes=[scene], frames=frames).sequences()
            if s.frames]
    if not seqs:
        raise ValueError(f"no 7-Scenes frames {frames.start}:{frames.stop} of '{scene}' "
                         f"under {root}")
    return seqs[0]
