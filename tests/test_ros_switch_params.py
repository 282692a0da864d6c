"""Switch parameters (model / on / off): YAML, and so ``-p name:=off``, reads on/off as
booleans; the node and the offline evaluator take them as "on"/"off" instead of refusing
(the node used to die at start-up with InvalidParameterTypeException)."""
from __future__ import annotations

import pytest

from a2si_core.node_params import PARAMETERS, SWITCH, normalize_value
from bags.evaluate_offline import node_parameters
from _ros import ros  # noqa: F401

SWITCHES = [name for name, entry in PARAMETERS.items() if entry[2] == SWITCH]


def test_switches_take_yaml_booleans_offline():
    assert SWITCHES == ["pnp_guided", "pnp_global_hypothesis", "view_matching"]
    for name in SWITCHES:
        assert node_parameters(["-p", f"{name}:=off"])[name] == "off"
        assert node_parameters(["-p", f"{name}:=true"])[name] == "on"
        assert node_parameters(["-p", f"{name}:='off'"])[name] == "off"
        assert node_parameters(["-p", f"{name}:=model"])[name] == "model"
        with pytest.raises(ValueError, match="must be one of"):
            node_parameters(["-p", f"{name}:=sometimes"])
    assert normalize_value("min_inliers", True) is True      # only switches are normalised


def test_the_node_starts_with_off_from_the_command_line(ros):
    rclpy = pytest.importorskip("rclpy")
    from rclpy.context import Context
    from rclpy.exceptions import InvalidParameterValueException
    from rclpy.signals import SignalHandlerOptions

    from a2si_ros.register_node import RegisterNode
    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros.domain, signal_handler_options=SignalHandlerOptions.NO,
               args=["--ros-args", "-p", "preset:=live", "-p", "pnp_guided:=off",
                     "-p", "pnp_global_hypothesis:=on"])
    try:
        node = RegisterNode(context=ctx, inference_thread=False)
        try:
            assert node.p["pnp_guided"] == "off" and node.p["pnp_global_hypothesis"] == "on"
            assert node.registrar.cfg.pnp.guided is False
            assert node.registrar.cfg.pnp.global_hypothesis is True
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros.domain, signal_handler_options=SignalHandlerOptions.NO,
               args=["--ros-args", "-p", "preset:=live", "-p", "pnp_guided:=sometimes"])
    try:
        with pytest.raises(InvalidParameterValueException, match="not one of"):
            RegisterNode(context=ctx, inference_thread=False)
    finally:
        rclpy.try_shutdown(context=ctx)
