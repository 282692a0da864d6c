"""`colcon build` of the repository (in a tmp copy, so no build/ install/ log/ appear in the
repo) yields what `ros2 run a2si_ros register_node` needs, and the built executable runs."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from _ros import REPO, diag_values, ros, wait_for  # noqa: F401

pytest.importorskip("rclpy")
COLCON = Path(sys.executable).parent / "colcon"
IGNORE = shutil.ignore_patterns(".venv", ".git", "build", "install", "log", "__pycache__",
                                ".pytest_cache", ".hypothesis", "*.egg-info", "runs", "tests")


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory):
    if not COLCON.is_file():
        pytest.skip(f"colcon not installed next to {sys.executable} "
                    "(pip install colcon-common-extensions)")
    ws = tmp_path_factory.mktemp("colcon_ws")
    shutil.copytree(REPO, ws / "src" / "a2si", ignore=IGNORE)
    proc = subprocess.run([str(COLCON), "--log-base", str(ws / "log"), "build",
                           "--base-paths", str(ws / "src"), "--build-base", str(ws / "build"),
                           "--install-base", str(ws / "install")],
                          cwd=ws, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PATH": f"{COLCON.parent}:{os.environ['PATH']}"})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return ws / "install"


def test_colcon_layout(colcon_install, monkeypatch):
    pkg = colcon_install / "a2si_ros"
    exe = pkg / "lib" / "a2si_ros" / "register_node"
    assert exe.is_file() and os.access(exe, os.X_OK)
    assert (pkg / "share" / "a2si_ros" / "package.xml").is_file()
    assert (pkg / "share" / "ament_index" / "resource_index" / "packages" / "a2si_ros").is_file()
    assert (pkg / "share" / "a2si_ros" / "config" / "register_node.yaml").is_file()
    assert not any((REPO / d).exists() for d in ("build", "install", "log")), \
        "colcon output leaked into the repository"
    from ament_index_python.packages import get_package_share_directory
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(pkg))
    assert Path(get_package_share_directory("a2si_ros")) == pkg / "share" / "a2si_ros"


def test_built_executable_starts_and_answers(colcon_install, ros):
    from rcl_interfaces.srv import GetParameters
    setup = colcon_install / "setup.bash"
    exe = colcon_install / "a2si_ros" / "lib" / "a2si_ros" / "register_node"
    params = colcon_install / "a2si_ros" / "share" / "a2si_ros" / "config" / "register_node.yaml"
    # as `ros2 run` would: the workspace sourced, the installed YAML, the live preset
    node = ros.start_node({"preset": "live"},
                          command=["bash", "-c",
                                   'source "$0" && exec "$1" --ros-args --params-file "$2" "${@:3}"',
                                   str(setup), str(exe), str(params)])
    c = ros.client()
    from diagnostic_msgs.msg import DiagnosticArray
    diags = c.collect(DiagnosticArray, "/diagnostics")
    cli = c.node.create_client(GetParameters, "/register_node/get_parameters")
    assert cli.wait_for_service(timeout_sec=90), node.output()[-3000:]
    fut = cli.call_async(GetParameters.Request(names=["mode", "sync_slop"]))
    assert wait_for(fut.done, 20)
    mode, slop = fut.result().values
    assert mode.string_value == "fragment" and slop.double_value == pytest.approx(0.05)
    assert wait_for(lambda: diags, 20), "no /diagnostics from the built executable"
    assert diag_values(diags[0][1])["_message"] == "waiting for input"
    assert node.stop(signal.SIGTERM) == 0, "SIGTERM did not shut the node down cleanly"


def test_yaml_documents_every_parameter_with_the_code_default():
    import yaml
    from a2si_ros.register_node import PARAMETERS
    text = (REPO / "config" / "register_node.yaml").read_text()
    values = yaml.safe_load(text)["register_node"]["ros__parameters"]
    assert set(values) == set(PARAMETERS)
    for name, (default, *_rest) in PARAMETERS.items():
        assert values[name] == default and type(values[name]) is type(default), name
    lines = text.splitlines()
    for name in PARAMETERS:
        i = next(k for k, ln in enumerate(lines) if ln.strip().startswith(f"{name}:"))
        assert lines[i - 1].strip().startswith("#"), f"{name} has no comment above it"
