"""a2si_core: the A2SI image-to-point-cloud registration model library (no ROS imports)."""
import os

# With OpenMP's default active wait, torch's threads spin against each other on a busy
# machine and a live registration slows from ~0.18 s to ~2.5 s (measured on 2 shared cores).
# Only effective before torch is first imported, which is why it sits here.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
