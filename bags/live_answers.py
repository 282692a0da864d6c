"""What the node answered for each image of a live evaluation, read from what the evaluator
recorded (``bags.evaluate_live``): its per-image reports on /diagnostics (``image_stamp``
key), its poses, and the drops its counters hold."""
from __future__ import annotations

from a2si_ros.sync import BUSY_DROPS


def reports(diagnostics: list[tuple[float, dict]]) -> dict[int, dict]:
    """The node's first per-image report for each image stamp (``image_stamp`` key)."""
    out = {}
    for _, v in diagnostics:
        stamp = v.get("image_stamp")
        if stamp and stamp.isdigit():
            out.setdefault(int(stamp), v)
    return out


def outcomes(diagnostics: list[tuple[float, dict]]) -> dict[int, tuple[float, str]]:
    """Image stamps the node reported on without a pose (not registered, rejected, bad
    input): {stamp: (wall time of the report, the node's reason)}; the node's per-image
    reports carry ``image_stamp``."""
    out = {}
    for wall, v in diagnostics:
        stamp = v.get("image_stamp")
        if not stamp or v.get("_message", "").startswith("registered"):
            continue
        try:
            out.setdefault(int(stamp), (wall, v.get("_message", "")))
        except ValueError:
            continue
    return out


def registered_reports(diagnostics: list[tuple[float, dict]]) -> set[int]:
    """Image stamps the node reported as registered (a pose's own report, late ones too)."""
    return {int(v["image_stamp"]) for _, v in diagnostics
            if str(v.get("image_stamp", "")).isdigit()
            and v.get("_message", "").startswith("registered")}


def answered(poses: dict, diagnostics: list[tuple[float, dict]]) -> int:
    """Images answered: a pose or a report each, plus the drops in the node's last counters
    (busy, unsynchronised) with no report of their own (a busy drop has both; counted twice,
    it ended the drain early: 2026-12-25)."""
    found = outcomes(diagnostics)
    counted = next((sum(int(n) for k, n in v.items() if str(n).isdigit() and
                        (k == "dropped.busy" or k.startswith("dropped.image.")))
                    for _, v in reversed(diagnostics) if "dropped.busy" in v), 0)
    reported = sum(reason in BUSY_DROPS for _, reason in found.values())
    return len(set(poses) | set(found)) + max(0, counted - reported)
