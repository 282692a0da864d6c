"""a2si_ros: the ROS 2 Jazzy localization node around a2si_core's Registrar.

- ``conversions``: Image / CameraInfo / PointCloud2 / poses <-> numpy (no cv_bridge).
- ``sync``: hand-written approximate-time synchroniser, keep-latest slot, rate meter.
- ``register_node``: the ``register_node`` executable (fragment and map mode).

See docs/ros.md.
"""
