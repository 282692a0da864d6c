"""Approximate-time synchronisation, keep-latest hand-off and rate metering (message_filters
is not available on these machines, and its policies do not report drops anyway).

``ApproximateSync`` pairs one message per stream whose stamps lie within ``slop`` of each
other, always preferring the newest such set. Memory is bounded: each stream keeps at most
``queue_size`` messages. Every message that leaves the synchroniser without being part of a
delivered set is counted, per stream and per reason:

- ``unmatched``: superseded by a delivered set (it was older than that set's member of its
  stream) or evicted from a full queue,
- ``out_of_order``: its stamp was not newer than the last delivered member of its stream.

``LatestSlot`` is the hand-off from subscription callbacks to the inference callback: a
single slot, overwritten by newer sets (counted as ``busy`` drops), so inference always
takes the newest input and never works through a backlog; a set that waits there too long
(``drop_if``) is also a ``busy`` drop.
"""
from __future__ import annotations

import threading
import time
from collections import Counter, deque
from typing import Any, Callable


DROP_REASONS = ("out_of_order", "unmatched")
# The node's answer for an image that a newer one replaced in the ``LatestSlot`` before
# inference took it (a2si-bag-eval counts an image so answered as dropped).
BUSY_DROP = ("dropped: a newer image came while the node was busy (keep-latest: the newest "
             "image is registered next)")
# ... and for one that waited there longer than ``max_busy_wait`` after its stamp (off by
# default): answered then rather than when the next image replaces it, so that a camera
# slower than 1 / max_busy_wait still gets an answer for every image in time.
WAIT_DROP = ("dropped: the node was still busy max_busy_wait after the image's stamp "
             "(keep-latest: the next image is registered instead)")
BUSY_DROPS = (BUSY_DROP, WAIT_DROP)
# The outcome that follows such an answer when the flow caught up through the image after a
# slow registration and ``publish_caught_up`` published its pose (a pose, late).
LATE_POSE = "registered late (the flow caught up through it after a slow registration)"


class ApproximateSync:
    """One deque per stream; ``add`` returns the newest complete set within ``slop`` or None.

    Stamps are integer nanoseconds. ``add`` and ``drop_counts`` may be called from
    different threads (subscriptions vs. diagnostics).
    """

    def __init__(self, streams: list[str], slop_s: float, queue_size: int = 10):
        if not streams:
            raise ValueError("ApproximateSync needs at least one stream")
        if slop_s < 0:
            raise ValueError(f"slop must be >= 0, got {slop_s}")
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        self.streams = list(streams)
        self.slop_ns = int(round(slop_s * 1e9))
        self.queue_size = queue_size
        self._queues: dict[str, deque] = {s: deque() for s in self.streams}
        self._last_out: dict[str, int] = {s: -1 for s in self.streams}
        self.dropped: Counter = Counter()   # (stream, reason) -> count
        self.delivered = 0
        self._lock = threading.Lock()

    def add(self, stream: str, stamp_ns: int, item: Any) -> dict[str, tuple[int, Any]] | None:
        """Insert ``item`` of ``stream`` stamped ``stamp_ns``; return {stream: (stamp, item)}
        for a completed set (its members and everything older leave the queues) or None."""
        if stream not in self._queues:
            raise ValueError(f"unknown stream '{stream}' (streams: {self.streams})")
        with self._lock:
            return self._add(stream, stamp_ns, item)

    def _add(self, stream: str, stamp_ns: int, item: Any) -> dict[str, tuple[int, Any]] | None:
        if stamp_ns <= self._last_out[stream]:
            self.dropped[(stream, "out_of_order")] += 1
            return None
        q = self._queues[stream]
        # Stamps usually arrive in order; an out-of-order one is placed where it belongs.
        idx = len(q)
        while idx > 0 and q[idx - 1][0] > stamp_ns:
            idx -= 1
        q.insert(idx, (stamp_ns, item))
        if len(q) > self.queue_size:
            q.popleft()
            self.dropped[(stream, "unmatched")] += 1
        match = self._newest_match()
        if match is None:
            return None
        for s, (stamp, _) in match.items():
            qs = self._queues[s]
            while qs and qs[0][0] <= stamp:
                old_stamp, _ = qs.popleft()
                if old_stamp != stamp:
                    self.dropped[(s, "unmatched")] += 1
            self._last_out[s] = stamp
        self.delivered += 1
        return match

    def _newest_match(self) -> dict[str, tuple[int, Any]] | None:
        if any(not q for q in self._queues.values()):
            return None
        best, best_key = None, None
        for pivot_stream in self.streams:
            for pivot_stamp, _ in self._queues[pivot_stream]:
                chosen = {}
                for s in self.streams:
                    chosen[s] = min(self._queues[s], key=lambda e: abs(e[0] - pivot_stamp))
                stamps = [e[0] for e in chosen.values()]
                if max(stamps) - min(stamps) > self.slop_ns:
                    continue
                key = (min(stamps), max(stamps))
                if best_key is None or key > best_key:
                    best, best_key = chosen, key
        return best

    def pending(self) -> int:
        """Messages queued across all streams, waiting for a match."""
        return sum(len(q) for q in self._queues.values())

    def reset(self) -> None:
        """Forget every queued message (counted as ``unmatched``) and every stream's last
        delivered stamp: for when the streams' clock jumped back (a bag replayed again), after
        which no new stamp would be newer than the old ones."""
        with self._lock:
            for s, q in self._queues.items():
                self.dropped[(s, "unmatched")] += len(q)
                q.clear()
                self._last_out[s] = -1

    def drop_counts(self) -> dict[str, int]:
        """{'<stream>.<reason>': count} for the diagnostics, zeros included, so a monitor sees
        every counter from the first report on."""
        with self._lock:
            return {f"{s}.{r}": self.dropped[(s, r)]
                    for s in self.streams for r in DROP_REASONS}


class LatestSlot:
    """Thread-safe single-item mailbox: ``put`` overwrites (counting the overwritten item as
    a ``busy`` drop, and handing it back so the caller can answer it), ``take`` empties it."""

    def __init__(self):
        self._lock = threading.Lock()
        self._item = None
        self.busy_drops = 0

    def put(self, item: Any) -> Any:
        """Store ``item``, replacing (and counting as a busy drop) one not yet taken; returns
        the replaced item, or None."""
        with self._lock:
            replaced, self._item = self._item, item
            if replaced is not None:
                self.busy_drops += 1
            return replaced

    def take(self) -> Any:
        """The stored item, or None when empty; the slot is empty afterwards."""
        with self._lock:
            item, self._item = self._item, None
            return item

    def drop_if(self, expired: Callable[[Any], bool]) -> Any:
        """The stored item when ``expired(item)`` holds, taken and counted as a busy drop;
        None (the slot unchanged) otherwise."""
        with self._lock:
            if self._item is None or not expired(self._item):
                return None
            item, self._item = self._item, None
            self.busy_drops += 1
            return item


class DroppedFrames:
    """The items a ``LatestSlot`` dropped since the last ``drain``, oldest first, at most
    ``capacity`` (0: none kept). When full, every second one goes (the oldest and the newest
    stay), so those kept still span the whole time the consumer was busy, evenly."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self._items: list = []
        self._lock = threading.Lock()

    def add(self, item: Any) -> None:
        """Keep ``item``, the newest (thinning the kept ones when they are too many)."""
        if self.capacity <= 0:
            return
        with self._lock:
            self._items.append(item)
            if len(self._items) > self.capacity:
                kept = self._items[::2]
                if kept[-1] is not self._items[-1]:
                    kept.append(self._items[-1])
                self._items = kept

    def drain(self) -> list:
        """The items kept, oldest first; none are kept afterwards."""
        with self._lock:
            items, self._items = self._items, []
        return items


class RateMeter:
    """Events per second over a sliding window, with bounded memory (at most ``max_events``
    timestamps are kept; beyond that the rate is computed from the kept span)."""

    def __init__(self, window_s: float = 5.0, max_events: int = 1000):
        self.window_s = window_s
        self._times: deque = deque(maxlen=max_events)
        self._lock = threading.Lock()
        self.total = 0

    def tick(self, now: float | None = None) -> None:
        """Record one event at ``now`` (default: ``time.monotonic()``) and count it in ``total``."""
        with self._lock:
            self._times.append(time.monotonic() if now is None else now)
            self.total += 1

    def rate(self, now: float | None = None) -> float:
        """Events per second at ``now``: events in the last ``window_s`` over the window (over the
        kept span once ``max_events`` are kept); 0.0 with none."""
        now = time.monotonic() if now is None else now
        with self._lock:
            while self._times and now - self._times[0] > self.window_s:
                self._times.popleft()
            n = len(self._times)
            if n == 0:
                return 0.0
            span = self.window_s if len(self._times) < self._times.maxlen else now - self._times[0]
            return n / max(span, 1e-9)
