"""The thread register_node runs inference on, outside the rclpy executor.

Why not an executor callback: with ``use_sim_time`` a /clock stream (100 Hz from our replayer,
1 kHz from Gazebo) wakes the executor for every message, and rclpy's MultiThreadedExecutor then
spends its own thread rebuilding wait sets in Python while the inference callback, which gives
the GIL back on every torch and numpy call, waits for it each time. Measured on this 2-core CPU
(docs/ros.md, "Threading"): a 110 ms job took 0.69 s median, 3.5 s at p90 behind a 100 Hz
/clock; on this thread, with a single-threaded executor for the rest, 0.13 s. The executor now
only converts, validates and hands off; this thread takes the newest set from the node's slot.
"""
from __future__ import annotations

import threading
from typing import Callable


class InferenceWorker:
    """Runs ``infer`` on one daemon thread each time it is triggered; triggers that arrive while
    ``infer`` runs are merged into one more run (``infer`` takes the newest input itself, so
    nothing queues). ``infer`` must not raise (register_node's catches everything)."""

    def __init__(self, infer: Callable[[], None], name: str = "a2si-inference"):
        self._infer = infer
        self._event = threading.Event()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def trigger(self) -> None:
        """Ask for one run of ``infer`` (now, or right after the current one)."""
        self._event.set()

    def stop(self, timeout_s: float = 5.0) -> None:
        """No run after the current one; waits up to ``timeout_s`` for it unless called from
        the worker itself (a lifecycle transition made inside ``infer``)."""
        self._stop = True
        self._event.set()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout_s)

    @property
    def alive(self) -> bool:
        """Whether the thread still runs (False after ``stop`` returned in time)."""
        return self._thread.is_alive()

    def _run(self) -> None:
        while True:
            self._event.wait()
            self._event.clear()
            if self._stop:
                return
            self._infer()
