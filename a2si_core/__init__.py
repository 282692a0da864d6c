"""a2si_core: the A2SI image-to-point-cloud registration model library (no ROS imports)."""
__version__ = "0.1.0"
