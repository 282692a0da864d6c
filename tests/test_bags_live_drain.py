"""The live evaluator's count of answered images, which ends its drain: each image once,
whether the node posed it, reported on it, or only counted it as dropped."""
from __future__ import annotations

from a2si_ros.sync import BUSY_DROP
from bags.evaluate_live import _answered


def _report(stamp: int, message: str) -> tuple[float, dict]:
    return 0.0, {"_message": message, "image_stamp": str(stamp)}


def _counters(busy: int, unmatched: int) -> tuple[float, dict]:
    return 0.0, {"dropped.busy": str(busy), "dropped.image.unmatched": str(unmatched),
                 "dropped.image.out_of_order": "0"}


def test_a_reported_busy_drop_counts_once():
    poses = {10: None, 11: None}
    diagnostics = [_report(12, BUSY_DROP), _report(13, BUSY_DROP), _counters(busy=2, unmatched=0)]
    # four images answered; the busy drops are in the reports and in the counter
    assert _answered(poses, diagnostics) == 4


def test_drops_without_a_report_of_their_own_count_from_the_counters():
    poses = {10: None}
    diagnostics = [_report(11, BUSY_DROP), _report(12, "rejected: 3 inliers < min_inliers 20"),
                   _counters(busy=1, unmatched=2)]
    # a pose, a busy drop, a rejection, and two images the synchroniser never matched
    assert _answered(poses, diagnostics) == 5


def test_an_image_posed_and_reported_counts_once():
    poses = {10: None}
    diagnostics = [_report(10, "registered: 120 inliers"), _report(10, "not registered: x")]
    assert _answered(poses, diagnostics) == 1
