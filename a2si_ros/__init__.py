"""a2si_ros: the ROS 2 Jazzy localization node around a2si_core's Registrar.

- ``conversions``: Image / CameraInfo / PointCloud2 / poses <-> numpy (no cv_bridge).
- ``sync``: hand-written approximate-time synchroniser, keep-latest slot, rate meter.
- ``register_node``: the ``register_node`` executable (fragment and map mode): parameters,
  subscriptions, the inference callback, publishing; its parts ``inputs`` (input callbacks
  and their policy) and ``diagnostics`` (/diagnostics, terminal lines). The per-image policy
  is ROS-free (``a2si_core.localizer``), so is the parameter table (``a2si_core.node_params``).
- ``environment``: the ROS environment every process that starts rclpy runs with.

See docs/ros.md.
"""
