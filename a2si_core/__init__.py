"""a2si_core: the A2SI image-to-point-cloud registration model library (no ROS imports)."""
import os

# With OpenMP's default active wait, torch's threads spin against each other on a busy
# machine and a live registration slows from ~0.18 s to ~2.5 s (measured on 2 shared cores).
# Only effective before torch is first imported, which is why it sits here.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# numpy's OpenBLAS starts a thread per core for every small matrix product (the guided step,
# the frustum crop); next to torch's own threads on a busy 2-core machine that made the
# shipped model 3x slower per frame (1.66 s against 0.54 s, a2si-bench --input real, 2026-12-17).
# Like the line above, only effective before numpy is first imported; set it to override.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__version__ = "0.1.0"
