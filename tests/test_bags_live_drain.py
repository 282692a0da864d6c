"""The live evaluator's count of answered images, which ends its drain: each image once,
whether the node posed it, reported on it, or only counted it as dropped."""
from __future__ import annotations

from a2si_ros.sync import BUSY_DROP
from bags.live_answers import answered, registered_reports
from _bags import tiny_map_bag  # noqa: F401 (fixture)


def _report(stamp: int, message: str) -> tuple[float, dict]:
    return 0.0, {"_message": message, "image_stamp": str(stamp)}


def _counters(busy: int, unmatched: int) -> tuple[float, dict]:
    return 0.0, {"dropped.busy": str(busy), "dropped.image.unmatched": str(unmatched),
                 "dropped.image.out_of_order": "0"}


def test_a_reported_busy_drop_counts_once():
    poses = {10: None, 11: None}
    diagnostics = [_report(12, BUSY_DROP), _report(13, BUSY_DROP), _counters(busy=2, unmatched=0)]
    # four images answered; the busy drops are in the reports and in the counter
    assert answered(poses, diagnostics) == 4


def test_drops_without_a_report_of_their_own_count_from_the_counters():
    poses = {10: None}
    diagnostics = [_report(11, BUSY_DROP), _report(12, "rejected: 3 inliers < min_inliers 20"),
                   _counters(busy=1, unmatched=2)]
    # a pose, a busy drop, a rejection, and two images the synchroniser never matched
    assert answered(poses, diagnostics) == 5


def test_an_image_posed_and_reported_counts_once():
    poses = {10: None}
    diagnostics = [_report(10, "registered: 120 inliers"), _report(10, "not registered: x")]
    assert answered(poses, diagnostics) == 1


def test_the_drain_waits_for_the_reports_of_poses_registered_late_or_trusted_too():
    diagnostics = [_report(10, BUSY_DROP), _report(11, "registered with 120 inliers"),
                   _report(10, "registered late (the flow caught up through it ...)"),
                   _report(12, "registered: the initial pose, trusted (trust_initial_pose)"),
                   _report(13, "rejected: 3 inliers < min_inliers 20"), _counters(1, 0)]
    assert registered_reports(diagnostics) == {10, 11, 12}


def test_a_pose_after_a_drop_answer_is_late_and_kept_out_of_the_latency(tiny_map_bag):
    from bags.evaluate_live import _score_live
    from bags.records import LATE
    from bags.replay import inspect_bag, read_frames, read_static_transforms
    from bags.report import summarize
    from a2si_core.geometry import invert_transform

    info = inspect_bag(tiny_map_bag)
    frames = list(read_frames(tiny_map_bag, info))
    stamps = [f.stamp_ns for f in frames]
    published = {ns: 100.0 + k for k, ns in enumerate(stamps)}      # wall time of each image
    # image 0 posed after 20 ms; image 1 answered as dropped after 30 ms, posed after 600 ms
    poses = {stamps[k]: (published[stamps[k]] + dt, "map",
                         invert_transform(frames[k].T_cam_from_cloud_gt))
             for k, dt in ((0, 0.02), (1, 0.6))}
    diagnostics = [(published[stamps[1]] + 0.03, {"_message": BUSY_DROP,
                                                  "image_stamp": str(stamps[1])})]
    records = _score_live(tiny_map_bag, info, read_static_transforms(tiny_map_bag), poses,
                          published, diagnostics)
    assert [r.status for r in records[:3]] == ["registered", "late", "dropped"]
    late = records[1]
    assert late.reason == LATE and late.success
    assert abs(late.latency_ms - 30) < 1e-6 and abs(late.pose_latency_ms - 600) < 1e-6
    s = summarize(records, live=True)
    assert s["registered"] == 2 and s["late"] == 1 and s["successful"] == 2
    assert abs(s["latency_ms_median"] - 20) < 1e-6          # the late pose is not in it
    assert abs(s["late_pose_ms_median"] - 600) < 1e-6
    assert abs(s["answered_within_150ms"] - 2 / len(records)) < 1e-9  # by the first answers
