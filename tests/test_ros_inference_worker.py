"""The inference thread (a2si_ros.inference_worker): triggers merge instead of queueing, stop
ends it (also from inside a run), and the node's inference runs on it with no executor spun."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from _ros import ros, wait_for  # noqa: F401
from a2si_ros.inference_worker import InferenceWorker

rclpy = pytest.importorskip("rclpy")


def test_triggers_during_a_run_merge_into_one_more_run():
    runs, release = [], threading.Event()

    def infer():
        runs.append(threading.current_thread().name)
        release.wait(5.0)

    worker = InferenceWorker(infer)
    worker.trigger()
    assert wait_for(lambda: len(runs) == 1, 5.0)
    for _ in range(5):                     # five sets arrive while the first one is processed
        worker.trigger()
    release.set()
    assert wait_for(lambda: len(runs) == 2, 5.0)
    time.sleep(0.2)
    assert runs == ["a2si-inference", "a2si-inference"]      # one more run, not five
    worker.stop()
    assert not worker.alive
    worker.trigger()                       # after stop: nothing runs, nothing raises
    time.sleep(0.1)
    assert len(runs) == 2


def test_stop_waits_for_the_run_in_progress_and_works_from_inside_it():
    done = []
    worker = InferenceWorker(lambda: (time.sleep(0.3), done.append(1)))
    worker.trigger()
    time.sleep(0.05)
    worker.stop()
    assert done == [1] and not worker.alive

    inner: list = []
    worker = InferenceWorker(lambda: (worker.stop(), inner.append(1)))
    worker.trigger()
    assert wait_for(lambda: inner == [1] and not worker.alive, 5.0)


def test_the_node_infers_on_its_own_thread_without_the_executor(ros):
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    from a2si_core.geometry import make_transform
    from a2si_ros.register_node import RegisterNode
    from test_ros_publish import _frame, _result

    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros.domain, signal_handler_options=SignalHandlerOptions.NO)
    node = RegisterNode(context=ctx, parameter_overrides=[Parameter("preset", value="live"),
                                                          Parameter("min_inliers", value=20)])
    try:
        seen = []

        def register(*_args, **_kwargs):
            seen.append(threading.current_thread().name)
            return _result(make_transform(np.eye(3), [0.0, 0.0, 2.0]))
        node.registrar.register = register
        frame = _frame(node.get_clock().now().nanoseconds)
        frame.cloud = np.zeros((100, 3), np.float32)
        node.slot.put(frame)
        node.wake.trigger()                # what the input callbacks do; nothing spins the node
        assert wait_for(lambda: node.counts["registered"] == 1, 10.0), node.last
        assert seen == ["a2si-inference"]
    finally:
        node.wake.stop()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
