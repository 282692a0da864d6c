"""The ROS environment every a2si process that starts rclpy runs with (no rclpy import).

Loopback-only discovery (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``: no DDS packet leaves
the machine), its own ``ROS_DOMAIN_ID`` (parallel runs do not cross-talk), ``ROS_LOG_DIR`` in
a temporary folder (rclpy writes a log file per init) and the project's Fast DDS profile
(config/fastdds.xml: 16 MiB shared-memory segments, UDP on 127.0.0.1 only). ``./run`` sets
the same in bash; the tests and ``a2si-bag-eval --live`` use ``ros_environment``.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

FASTDDS_PROFILE = Path(__file__).resolve().parents[1] / "config" / "fastdds.xml"


def ros_environment(env: dict | None = None, domain_id: int | None = None,
                    log_dir: str | Path | None = None) -> dict[str, str]:
    """A copy of ``env`` (default: os.environ) with the mandatory settings: discovery on
    loopback always; ``domain_id`` and ``log_dir`` when given, else kept where set (a domain
    from the process id and a fresh temporary log folder where not); the Fast DDS profile
    where none is set and the file exists."""
    env = dict(os.environ if env is None else env)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(domain_id)
    else:
        env.setdefault("ROS_DOMAIN_ID", str(40 + os.getpid() % 30))
    if log_dir is not None:
        env["ROS_LOG_DIR"] = str(log_dir)
    elif "ROS_LOG_DIR" not in env:
        env["ROS_LOG_DIR"] = tempfile.mkdtemp(prefix="a2si-roslog-")
    if "FASTRTPS_DEFAULT_PROFILES_FILE" not in env and FASTDDS_PROFILE.is_file():
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(FASTDDS_PROFILE)
    return env
