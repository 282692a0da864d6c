"""Sim time on replay (issue 20, item 6): the replayer's /clock follows the bag's stamps, and
the node run by a2si-bag-eval --live on use_sim_time keeps its max_image_age check on."""
from __future__ import annotations

import threading
import time
from pathlib import Path


from bags import evaluate
from bags.replay import CLOCK_HZ, CLOCK_TOPIC, Replayer, _messages
from bags.convert import TYPESTORE
from _bags import ros_env, tiny_bag  # noqa: F401 (fixtures)

REPO = Path(__file__).resolve().parents[1]


def _image_stamps(bag: Path) -> list[int]:
    out = []
    for _, _, raw in _messages(bag, ["/camera/image_raw"]):
        st = TYPESTORE.deserialize_cdr(raw, "sensor_msgs/msg/Image").header.stamp
        out.append(st.sec * 10**9 + st.nanosec)
    return out


def test_clock_follows_the_replayed_stamps(ros_env, tiny_bag):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile
    from rosgraph_msgs.msg import Clock
    stamps = _image_stamps(tiny_bag)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    clock: list[int] = []
    try:
        node = rclpy.create_node("simtime_test", context=ctx)
        node.create_subscription(Clock, CLOCK_TOPIC,
                                 lambda m: clock.append(m.clock.sec * 10**9 + m.clock.nanosec),
                                 QoSProfile(depth=1000))
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        spin = threading.Thread(target=ex.spin, daemon=True)
        spin.start()
        rate = 2.0
        rep = Replayer(node, tiny_bag, rate=rate)
        assert rep.wait_for_subscribers([CLOCK_TOPIC], 10.0)
        rep.start_clock()
        time.sleep(1.0)                                  # held at the bag's start before run
        held = len(clock)
        sent = rep.run()
        end_of_replay = rep.bag_time_ns()
        time.sleep(0.5)                                  # runs on after the replay ...
        rep.stop_clock()
        stopped_at = rep.clock_count
        time.sleep(0.3)                                  # ... until stopped
        assert rep.clock_count == stopped_at
        time.sleep(0.5)                                  # let the last messages arrive
        ex.shutdown(timeout_sec=1.0)
    finally:
        rclpy.try_shutdown(context=ctx)
    # bag messages (/clock not counted): 5 x 4 streams and the one /tf_static, replayed
    # now that ./run setup builds tf2_msgs
    assert rep.skipped == [] and sent == 5 * 4 + 1
    info = rep.info
    assert held > 10 and set(clock[:held]) == {info.start_ns}
    assert clock == sorted(clock)                        # never goes back
    # Each message's stamp is on /clock just before it, unless the 100 Hz ticker got there
    # first (the clock never goes back, so a late stamp is not re-sent): either way the clock
    # reaches every stamp within a few ticks of bag time.
    tick_ns = rate * 1e9 / CLOCK_HZ
    for s in stamps:
        assert min(c - s for c in clock if c >= s) <= 5 * tick_ns, s
    for a, b in zip(stamps, stamps[1:]):                 # and ticks in between: in step
        between = [c for c in clock if a < c < b]
        assert len(between) >= 3, (a, b, between)
    # It kept running at the rate after the replay: ~0.5 s wall = ~1 s of bag time.
    assert clock[-1] > stamps[-1] + 0.5 * 0.5 * rate * 1e9
    assert end_of_replay >= stamps[-1]


def test_live_replay_keeps_max_image_age_on(ros_env, tiny_bag, tmp_path):
    """A max_image_age that refuses every stamp of the bag under wall time (they are from
    2023); on the replayer's /clock the node answers the frames."""
    max_age = 1.0
    stamps = _image_stamps(tiny_bag)
    assert time.time() - stamps[-1] * 1e-9 > 1e7 * max_age     # stale by wall time
    cmd = evaluate.node_command(evaluate.inspect_bag(tiny_bag), None, "/a2si/pose")
    assert "use_sim_time:=true" in cmd and not any("max_image_age" in c for c in cmd)
    # rate 0.05: an image every 6.7 s of wall time, 1 s of bag time = 20 s of wall time to
    # answer it, so a loaded machine neither drops nor (rightly) refuses one as stale (with
    # 0.5 s, one frame of five was refused once in a full fresh-clone run, after the shipped
    # settings gained the second pose hypothesis; it is switched off here: this test is
    # about the clock, not the model).
    records, extras = evaluate.evaluate_live(
        tiny_bag, rate=0.05, out_dir=tmp_path, progress=False,
        node_args=["-p", f"max_image_age:={max_age}", "-p", "min_inliers:=0",
                   "-p", "pnp_global_hypothesis:='off'"])
    log = Path(extras["node_log"]).read_text(errors="replace")
    assert extras["node_exit_code"] == 0, log
    assert len(records) == 5
    # Every frame is answered. One of five once went unanswered in a full-suite run while
    # inference was a MultiThreadedExecutor callback, starved by the /clock stream (issue 20,
    # docs/ros.md "Threading"); it now runs on its own thread.
    answered = [r for r in records if r.status in ("registered", "failed")]
    assert len(answered) == 5, [(r.status, r.reason) for r in records]
    assert not [r.reason for r in records if "stale" in r.reason or "future" in r.reason]
    counts = extras["node_counts"]
    assert counts["registered"] + counts["rejected"] + counts["not_registered"] == 5, counts
    assert "stale" not in log and "in the future" not in log, log


def test_wall_time_control_refuses_the_same_bag(ros_env, tiny_bag, tmp_path):
    """The control of the test above: the same run on the wall clock refuses every image as
    stale, so it is /clock that lets them through."""
    records, extras = evaluate.evaluate_live(
        tiny_bag, rate=0.5, out_dir=tmp_path, progress=False,
        node_args=["-p", "max_image_age:=0.5", "-p", "use_sim_time:=false"])
    assert extras["node_exit_code"] == 0
    assert [r.status for r in records] == ["failed"] * 5
    assert all("stale" in r.reason for r in records), [r.reason for r in records]
