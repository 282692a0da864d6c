"""a2si_core.tf_tree: the latest transform of every frame, as /tf and /tf_static carry them
(no ROS: tf2_ros is not on PyPI, and the node needs only a small part of its buffer).

TF is a tree: every child frame has one parent, and a message on /tf or /tf_static says
``T_parent_from_child`` at a stamp. ``TransformTree`` keeps, per child, the latest of them
(static ones for good, dynamic ones until a newer one comes), and ``lookup`` chains them
through the common ancestor. Unlike tf2 there is no time interpolation: the node asks for
what it needs now (the camera extrinsic, odom -> base_link at the newest stamp), and a
dynamic transform older than ``max_age_ns`` against the query's stamp is refused, so a
stopped odometry is reported instead of being used for ever.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from a2si_core.geometry import invert_transform

# More links than any robot's tree has: a longer walk is a cycle in the messages.
MAX_DEPTH = 64


class TransformMissing(LookupError):
    """The tree cannot give the transform; the message names the link that is missing."""


@dataclass(frozen=True)
class Link:
    """One edge of the tree: ``T_parent_from_child`` at ``stamp_ns``."""
    parent: str
    T_parent_from_child: np.ndarray
    stamp_ns: int
    static: bool


class TransformTree:
    """Latest-only TF buffer; thread-safe (subscription callbacks write, inference reads)."""

    def __init__(self):
        self._links: dict[str, Link] = {}
        self._lock = threading.Lock()

    def set(self, parent: str, child: str, T_parent_from_child: np.ndarray, stamp_ns: int,
            static: bool) -> None:
        """Record one transform. A static one replaces anything for ``child``; a dynamic one
        does not replace a static one (tf2 warns about such trees) nor a newer dynamic one."""
        if not parent or not child or parent == child:
            raise ValueError(f"a transform needs two different frame names, got "
                             f"'{parent}' -> '{child}'")
        T = np.asarray(T_parent_from_child, np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"transform '{parent}' -> '{child}' is not a finite 4x4 matrix")
        with self._lock:
            old = self._links.get(child)
            if not static and old is not None and (old.static or old.stamp_ns > stamp_ns):
                return
            self._links[child] = Link(parent, T, int(stamp_ns), static)

    def frames(self) -> set[str]:
        """Every frame named by a recorded transform."""
        with self._lock:
            return set(self._links) | {link.parent for link in self._links.values()}

    def _chain(self, frame: str, links: dict[str, Link]) -> list[tuple[str, Link | None]]:
        """``frame`` and its ancestors up to the root: [(frame, link to its parent), ...]."""
        out, seen = [], set()
        while frame is not None and len(out) < MAX_DEPTH:
            if frame in seen:
                raise TransformMissing(f"the transforms form a cycle through '{frame}'")
            seen.add(frame)
            link = links.get(frame)
            out.append((frame, link))
            frame = link.parent if link is not None else None
        return out

    def lookup(self, target: str, source: str, stamp_ns: int | None = None,
               max_age_ns: int | None = None) -> tuple[np.ndarray, int]:
        """(T_target_from_source, stamp of its oldest dynamic link, or -1 when all static).

        ``max_age_ns`` with ``stamp_ns``: a dynamic link older than that before ``stamp_ns``
        is refused. Raises TransformMissing naming what is missing."""
        if target == source:
            return np.eye(4), -1
        with self._lock:
            links = dict(self._links)
        up_s, up_t = self._chain(source, links), self._chain(target, links)
        common = {f for f, _ in up_s} & {f for f, _ in up_t}
        if not common:
            known = "no transform at all" if not links else (
                f"'{source}' is under '{up_s[-1][0]}', '{target}' under '{up_t[-1][0]}'")
            raise TransformMissing(f"no transform between '{target}' and '{source}' ({known})")
        root = next(f for f, _ in up_s if f in common)
        oldest = -1

        def to_root(chain) -> np.ndarray:
            nonlocal oldest
            T = np.eye(4)
            for frame, link in chain:
                if frame == root:
                    break
                if not link.static:
                    if (max_age_ns is not None and stamp_ns is not None
                            and stamp_ns - link.stamp_ns > max_age_ns):
                        raise TransformMissing(
                            f"transform '{link.parent}' -> '{frame}' is "
                            f"{(stamp_ns - link.stamp_ns) * 1e-9:.2f} s old")
                    oldest = link.stamp_ns if oldest < 0 else min(oldest, link.stamp_ns)
                T = link.T_parent_from_child @ T
            return T                            # T_root_from_frame
        T_root_from_source = to_root(up_s)
        T_root_from_target = to_root(up_t)
        return invert_transform(T_root_from_target) @ T_root_from_source, oldest

    def camera_from_cloud(self, camera_frame: str, cloud_frame: str, stamp_ns: int | None = None,
                          max_age_ns: int | None = None) -> np.ndarray | None:
        """Fragment mode's prior: T_camera_from_cloud when the tree links two different,
        named frames (``lookup``'s age rule), else None (nothing to register in but the
        cloud's own frame). The node asks it of its TF buffer, the offline evaluator of the
        bag's /tf_static."""
        if not camera_frame or not cloud_frame or camera_frame == cloud_frame:
            return None
        try:
            return self.lookup(camera_frame, cloud_frame, stamp_ns, max_age_ns)[0]
        except TransformMissing:
            return None
