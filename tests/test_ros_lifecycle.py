"""register_node as a managed (lifecycle) node (issue 20, item 5).

In process: with ``autostart: false`` the node stays unconfigured (no model, no inputs);
configure loads the model and subscribes to the latched map (indexed while inactive);
activate subscribes to the camera; deactivate unsubscribes and keeps the map; cleanup drops
model and map; a configure that fails (a missing checkpoint) is a FAILURE, not a crash. As a
process, driven the way nav2's lifecycle_manager drives it: the standard
``<node>/change_state`` and ``<node>/get_state`` services.
"""
from __future__ import annotations

import numpy as np
import pytest

from _ros import MODEL_PARAMS, ros, wait_for  # noqa: F401

rclpy = pytest.importorskip("rclpy")

from lifecycle_msgs.msg import State, Transition  # noqa: E402
from lifecycle_msgs.srv import ChangeState, GetState  # noqa: E402
from rclpy.lifecycle import TransitionCallbackReturn  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from sensor_msgs.msg import Image  # noqa: E402

from a2si_ros.conversions import ns_to_stamp, numpy_to_cloud  # noqa: E402
from a2si_ros.register_node import RegisterNode  # noqa: E402

SUCCESS, FAILURE = TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE


@pytest.fixture
def managed(ros):
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions
    made = []

    def make(**params) -> RegisterNode:
        ctx = Context()
        rclpy.init(context=ctx, domain_id=ros.domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        overrides = [Parameter("preset", value="live"), Parameter("autostart", value=False)]
        node = RegisterNode(context=ctx, parameter_overrides=overrides + [
            Parameter(k, value=v) for k, v in params.items()])
        made.append((ctx, node))
        return node
    yield make
    for ctx, node in made:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def _topics(node) -> set[str]:
    return {s.topic_name.rsplit("/", 1)[-1] for s in node.subscriptions}


def test_transitions_create_and_release_what_each_state_has(managed):
    node = managed(mode="map")
    assert node.registrar is None and node.lifecycle_state == "unconfigured"
    assert not {"image", "camera_info", "map_cloud"} & _topics(node)
    assert node.trigger_configure() == SUCCESS and node.lifecycle_state == "inactive"
    assert node.registrar is not None
    assert "map_cloud" in _topics(node) and not {"image", "camera_info"} & _topics(node)
    cloud = np.random.default_rng(0).uniform(-2, 2, (500, 3)).astype(np.float32)
    _, (_, _, on_map, _) = node._sized["map"]
    on_map(serialize_message(numpy_to_cloud(cloud, "world", ns_to_stamp(1))))
    assert len(node.localizer.map_points) == 500          # indexed while inactive
    assert node.trigger_activate() == SUCCESS and node.lifecycle_state == "active"
    assert {"image", "camera_info", "prior_pose", "initialpose"} <= _topics(node)
    assert any(s.srv_name.endswith("relocalize") for s in node.services)
    assert node.trigger_deactivate() == SUCCESS
    assert not {"image", "camera_info", "prior_pose"} & _topics(node)
    assert not any(s.srv_name.endswith("relocalize") for s in node.services)
    assert len(node.localizer.map_points) == 500          # the map stays
    assert node.trigger_activate() == SUCCESS and "image" in _topics(node)
    assert node.trigger_deactivate() == SUCCESS and node.trigger_cleanup() == SUCCESS
    assert node.registrar is None and node.localizer is None
    assert "map_cloud" not in _topics(node) and node.lifecycle_state == "unconfigured"
    assert node.trigger_configure() == SUCCESS               # and again
    assert node.localizer.map_points is None and node.trigger_shutdown() == SUCCESS


def test_a_cleanup_during_inference_publishes_nothing_and_raises_nothing(managed):
    """The lifecycle services run beside the inference thread: an image being registered
    when cleanup releases the localizer and publishers finishes quietly."""
    from a2si_core.geometry import make_transform
    from test_ros_publish import _frame, _result
    node = managed()
    assert node.trigger_configure() == SUCCESS and node.trigger_activate() == SUCCESS

    def register_then_cleanup(*_args, **_kwargs):
        assert node.trigger_deactivate() == SUCCESS and node.trigger_cleanup() == SUCCESS
        return _result(make_transform(np.eye(3), [0.0, 0.0, 2.0]))   # registered
    node.registrar.register = register_then_cleanup
    frame = _frame(node.get_clock().now().nanoseconds)
    frame.cloud = np.zeros((100, 3), np.float32)
    worker = node.wake
    node.slot.put(frame)
    worker.trigger()                                # on the inference thread, as in the node
    assert wait_for(lambda: node.counts["registered"] == 1, 10.0)
    assert wait_for(lambda: not worker.alive, 5.0)  # cleanup stopped it from inside: no deadlock
    assert node.localizer is None and node.pub_pose is None and node.wake is None
    assert node.counts["errors"] == 0
    node.slot.put(frame)
    node._infer()                                   # unconfigured: nothing happens


def test_a_failed_configure_leaves_the_node_unconfigured(managed, tmp_path):
    node = managed(preset="", checkpoint=str(tmp_path / "missing.pt"))
    assert node.trigger_configure() == FAILURE
    assert node.registrar is None and node.lifecycle_state == "unconfigured"
    assert "file does not exist" in str(node._configure_error)
    assert not _topics(node) - {"parameter_events"}


def test_autostart_configures_and_activates(ros):
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions
    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros.domain, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = RegisterNode(context=ctx, parameter_overrides=[Parameter("preset", value="live")])
        assert node.lifecycle_state == "active" and {"image", "cloud"} <= _topics(node)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_driven_over_the_lifecycle_services_like_nav2(ros):
    node = ros.start_node({**MODEL_PARAMS, "autostart": False})
    c = ros.client()
    change = c.node.create_client(ChangeState, "/register_node/change_state")
    get = c.node.create_client(GetState, "/register_node/get_state")
    assert change.wait_for_service(timeout_sec=90), node.output()[-3000:]
    image_pub = c.publisher(Image, "image")

    def state() -> int:
        fut = get.call_async(GetState.Request())
        assert wait_for(fut.done, 20)
        return fut.result().current_state.id

    def transition(tid) -> bool:
        fut = change.call_async(ChangeState.Request(transition=Transition(id=tid)))
        assert wait_for(fut.done, 120), node.output()[-3000:]
        return fut.result().success

    assert state() == State.PRIMARY_STATE_UNCONFIGURED
    assert transition(Transition.TRANSITION_CONFIGURE)            # loads the model
    assert state() == State.PRIMARY_STATE_INACTIVE
    assert image_pub.get_subscription_count() == 0
    assert transition(Transition.TRANSITION_ACTIVATE)
    assert state() == State.PRIMARY_STATE_ACTIVE
    assert wait_for(lambda: image_pub.get_subscription_count() == 1, 10)
    assert transition(Transition.TRANSITION_DEACTIVATE)
    assert wait_for(lambda: image_pub.get_subscription_count() == 0, 10)
    assert node.alive and node.stop() == 0


def test_diagnostics_once_a_second_named_after_the_node(ros):
    """issue 20, item 8: the periodic status comes every diagnostics_period (1 s), and its
    name carries the node's namespace and name, so two nodes' statuses never collide."""
    import time

    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros.domain, signal_handler_options=SignalHandlerOptions.NO)
    try:
        nodes = [RegisterNode(context=ctx, namespace=ns,
                              parameter_overrides=[Parameter("preset", value="live")])
                 for ns in ("cam0", "cam1")]
        listener = rclpy.create_node("diag_listener", context=ctx)
        got: list = []
        listener.create_subscription(DiagnosticArray, "/diagnostics",
                                     lambda m: got.append((time.monotonic(), m)), 50)
        ex = SingleThreadedExecutor(context=ctx)
        for n in nodes + [listener]:
            ex.add_node(n)
        end = time.monotonic() + 4.5
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        ex.shutdown()
        for n in nodes:
            n.destroy_node()
        listener.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    names = {}
    for t, arr in got:
        (st,) = arr.status
        names.setdefault(st.name, []).append(t)
        assert {kv.key: kv.value for kv in st.values}["lifecycle_state"] == "active"
    assert set(names) == {"cam0/register_node: localization", "cam1/register_node: localization"}
    for times in names.values():                  # periodic only: no input, so no events
        assert 3 <= len(times) <= 5, times
        assert 0.7 < float(np.median(np.diff(times))) < 1.3
