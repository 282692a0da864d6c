"""launch/register_node.launch.xml, rviz/a2si.rviz and package.xml (issue 20, item 4), checked
without a ROS install: ros2launch is not installable from pip, so the launch file is held to
the XML launch format as Jazzy's parsers read it, element by element and attribute by attribute.

The allow-list is what the parsers accept (launch's DeclareLaunchArgument.parse, launch_ros's
Node.parse and ExecuteProcess.parse: ``pkg`` / ``exec`` / ``namespace``, nested ``param`` with
``name`` + ``value`` or ``from``, ``remap`` with ``from`` + ``to``). The design article's XSD
(ros2/design articles/specs/launch.0.1.1.xsd) names node attributes ``package`` /
``executable`` / ``ns`` instead; the parsers do not read those (a ``<node>`` without ``exec``
fails to parse), so they are not allowed here.
"""
from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
LAUNCH = REPO / "launch" / "register_node.launch.xml"
RVIZ = REPO / "rviz" / "a2si.rviz"
PACKAGE = "a2si_ros"

# element -> (attributes it may carry, children it may hold); "if" / "unless" are allowed on
# every action (the format's conditions).
CONDITIONS = {"if", "unless"}
ALLOWED: dict[str, tuple[set[str], set[str]]] = {
    "launch": ({"version"}, {"arg", "let", "node", "executable", "include", "group",
                             "set_env", "unset_env"}),
    "arg": ({"name", "default", "description"} | CONDITIONS, {"choice"}),
    "choice": ({"value"}, set()),
    "let": ({"name", "value"} | CONDITIONS, set()),
    "node": ({"pkg", "exec", "name", "namespace", "exec_name", "args", "ros_args", "output",
              "respawn", "respawn_delay", "launch-prefix", "cwd"} | CONDITIONS,
             {"param", "remap", "env"}),
    "param": ({"name", "value", "sep", "from"}, {"param"}),
    "remap": ({"from", "to"}, set()),
    "env": ({"name", "value"}, set()),
}
# the substitutions the file may use: $(var NAME) and $(find-pkg-share PACKAGE)
SUBSTITUTION = re.compile(r"\$\((\S+)\s+([^)]*)\)")
SUBSTITUTIONS = {"var", "find-pkg-share"}


def _config_defaults() -> dict:
    return yaml.safe_load((REPO / "config" / "register_node.yaml").read_text())[
        "register_node"]["ros__parameters"]


def _setup_arguments(monkeypatch) -> dict:
    """The arguments setup.py hands to setuptools.setup (data_files, entry points), captured
    instead of building anything."""
    import runpy

    import setuptools
    captured: dict = {}
    monkeypatch.setattr(setuptools, "setup", lambda **kwargs: captured.update(kwargs))
    monkeypatch.chdir(REPO)     # setup.py globs config/, launch/, rviz/ relative to itself
    runpy.run_path(str(REPO / "setup.py"))
    return captured


@pytest.fixture(scope="module")
def launch() -> ET.Element:
    return ET.parse(LAUNCH).getroot()


def test_launch_file_uses_only_the_xml_launch_format(launch):
    assert launch.tag == "launch"
    for parent in launch.iter():
        assert parent.tag in ALLOWED, f"<{parent.tag}> is not a launch XML element"
        attributes, children = ALLOWED[parent.tag]
        unknown = set(parent.attrib) - attributes
        assert not unknown, f"<{parent.tag}> has attributes the parser rejects: {unknown}"
        for child in parent:
            assert child.tag in children, f"<{child.tag}> may not be inside <{parent.tag}>"
    for param in launch.iter("param"):
        # a param is either a file to load or one name = value
        assert ("from" in param.attrib) != ("name" in param.attrib), param.attrib
        assert ("value" in param.attrib) == ("name" in param.attrib), param.attrib
    for remap in launch.iter("remap"):
        assert set(remap.attrib) == {"from", "to"}


def test_launch_arguments_are_declared_and_substitutions_known(launch):
    declared = {arg.get("name") for arg in launch.findall("arg")}
    assert {"params_file", "use_sim_time", "autostart", "publish_tf", "image", "camera_info",
            "cloud", "map_cloud"} <= declared
    used = set()
    for element in launch.iter():
        for value in element.attrib.values():
            for kind, argument in SUBSTITUTION.findall(value):
                assert kind in SUBSTITUTIONS, f"unexpected substitution $({kind} ...)"
                if kind == "var":
                    used.add(argument.strip())
                else:
                    assert argument.strip() == PACKAGE
    assert used <= declared, f"undeclared launch arguments: {used - declared}"
    assert declared <= used, f"declared but unused: {declared - used}"


def test_launch_node_is_the_packaged_executable_with_the_params_file(launch, monkeypatch):
    (node,) = launch.findall("node")
    assert node.get("pkg") == PACKAGE
    setup = _setup_arguments(monkeypatch)
    scripts = dict(s.split(" = ", 1) for s in setup["entry_points"]["console_scripts"])
    assert node.get("exec") in scripts and scripts[node.get("exec")].startswith(PACKAGE)
    # the params file's top-level key is the node name: only a node of that name reads it
    assert node.get("name") == "register_node"
    params_file = next(a for a in launch.findall("arg") if a.get("name") == "params_file")
    share = f"$(find-pkg-share {PACKAGE})/"
    default = params_file.get("default")
    assert default.startswith(share)
    relative = default[len(share):]
    assert (REPO / relative).is_file()
    installed = {f"{target}/{Path(f).name}" for target, files in setup["data_files"]
                 for f in files}
    assert f"share/{PACKAGE}/{relative}" in installed
    params = node.findall("param")
    assert params[0].get("from") == "$(var params_file)"   # first, so the args override it
    assert {p.get("name"): p.get("value") for p in params[1:]}["use_sim_time"] == \
        "$(var use_sim_time)"
    mode = next(a for a in launch.findall("arg") if a.get("name") == "mode")
    assert mode.get("default") == _config_defaults()["mode"]
    # arguments that override the params file default to what the file says
    args = {a.get("name"): a.get("default") for a in launch.findall("arg")}
    for name in ("autostart", "publish_tf"):
        assert {p.get("name"): p.get("value") for p in params[1:]}[name] == f"$(var {name})"
        assert args[name] == str(_config_defaults()[name]).lower(), name


def test_launch_remaps_default_to_the_configured_topic_names(launch):
    config = _config_defaults()
    args = {a.get("name"): a.get("default") for a in launch.findall("arg")}
    remaps = {r.get("from"): r.get("to") for r in launch.iter("remap")}
    for arg, parameter in (("image", "image_topic"), ("camera_info", "camera_info_topic"),
                           ("cloud", "cloud_topic"), ("map_cloud", "map_topic")):
        assert remaps[config[parameter]] == f"$(var {arg})", arg
        assert args[arg] == config[parameter], arg


def test_rviz_config_shows_the_node_topics_in_the_map_frame():
    config = _config_defaults()
    rviz = yaml.safe_load(RVIZ.read_text())
    manager = rviz["Visualization Manager"]
    assert manager["Global Options"]["Fixed Frame"] == "map"
    topics = {d["Class"].split("/")[-1] + ":" + d["Name"]: d["Topic"]["Value"].lstrip("/")
              for d in manager["Displays"] if "Topic" in d}
    by_class = {}
    for key, topic in topics.items():
        by_class.setdefault(key.split(":")[0], set()).add(topic)
    assert by_class["PointCloud2"] == {config["map_topic"]}
    assert by_class["Image"] == {config["image_topic"], config["match_image_topic"]}
    assert by_class["Pose"] == {config["pose_topic"]}
    assert by_class["PoseWithCovariance"] == {config["pose_cov_topic"]}
    (map_display,) = [d for d in manager["Displays"] if d["Class"].endswith("PointCloud2")]
    # the map is latched: only a transient-local subscription receives it after the fact
    assert map_display["Topic"]["Durability Policy"] == "Transient Local"
    (tool,) = [t for t in manager["Tools"] if t["Class"].endswith("SetInitialPose")]
    assert tool["Topic"]["Value"].lstrip("/") == config["initialpose_topic"]


def test_setup_installs_the_launch_and_rviz_files(monkeypatch):
    installed = {(target, f) for target, files in _setup_arguments(monkeypatch)["data_files"]
                 for f in files}
    assert (f"share/{PACKAGE}/launch", "launch/register_node.launch.xml") in installed
    assert (f"share/{PACKAGE}/rviz", "rviz/a2si.rviz") in installed


def test_package_xml_lists_every_ros_package_the_code_imports():
    """rosdep installs what package.xml names: every ROS package imported by a2si_ros and
    bags (rclpy, *_msgs, *_srvs, rcl_interfaces) must be an exec_depend."""
    import ast
    depends = {e.text for e in ET.parse(REPO / "package.xml").getroot().iter("exec_depend")}
    imported = set()
    for path in list((REPO / "a2si_ros").glob("*.py")) + list((REPO / "bags").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module] if isinstance(node, ast.ImportFrom) and node.module else [])
            for name in names:
                top = name.split(".")[0]
                if top in ("rclpy", "rcl_interfaces", "builtin_interfaces") or \
                        top.endswith(("_msgs", "_srvs")):
                    imported.add(top)
    assert {"rclpy", "tf2_msgs"} <= imported
    assert imported <= depends, f"imported but not in package.xml: {imported - depends}"
    assert "lifecycle_msgs" in depends            # what rclpy.lifecycle imports
