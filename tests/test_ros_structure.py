"""The node's structure (issue 22): the parameter table and the per-image policy import
without rclpy (offline evaluation needs no ROS), and no a2si_ros module is over ~400 lines
without saying why at its top."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MAX_LINES = 420


def test_parameter_table_and_policy_import_without_rclpy():
    code = ("import sys; import a2si_core.node_params, a2si_core.localizer, a2si_ros.environment, "
            "a2si_core.tf_tree, a2si_core.base_pose; "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
            "('rclpy', 'sensor_msgs', 'geometry_msgs')); print(bad); sys.exit(bool(bad))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_node_modules_are_short_or_say_why():
    for path in sorted((REPO / "a2si_ros").glob("*.py")):
        text = path.read_text()
        lines = text.count("\n")
        if lines > MAX_LINES:
            head = text.split('"""', 2)[1]
            assert "on purpose" in head, f"{path.name}: {lines} lines and no reason at its top"


def test_node_module_reexports_what_its_users_import():
    import pytest
    pytest.importorskip("rclpy")
    from a2si_core.node_params import PARAMETERS
    from a2si_ros import register_node
    assert register_node.PARAMETERS is PARAMETERS      # tests and a2si-bench read it there
    assert {"Frame", "RegisterNode", "T_OPTICAL_FROM_BODY"} <= set(register_node.__all__)
