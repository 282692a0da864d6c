"""The view index's lifecycle in the Localizer (``MapViewSearch``): built once per map and
camera, in the background in the node (a daemon thread it stops before it goes), in the
call offline; what the index is and how it searches: ``view_search``, ``view_index``.
"""
from __future__ import annotations

import threading
from typing import Callable

from a2si_core.view_index import ViewIndex
from a2si_core.view_index_cache import cache_path, cached_or_built
from a2si_core.view_search import ViewSearchConfig


class _Build:
    """One background build: a daemon thread (a node shutting down never waits for it) and
    its outcome."""

    def __init__(self, key: str, job: Callable[["_Build"], ViewIndex], loading: bool):
        self.key = key
        self.cancelled = threading.Event()
        self.done = threading.Event()
        self.index: ViewIndex | None = None
        self.error: BaseException | None = None
        self.progress = (0, 0)
        self.loading = loading     # reading the index from the cache, not building it
        # the latest partial index of the build (ViewIndex.build's snapshot) and the last one
        # handed out for a search: each is searched once
        self.partial: ViewIndex | None = None
        self.handed: ViewIndex | None = None

        def run():
            try:
                self.index = job(self)
            except BaseException as exc:       # reported by the next index() call
                self.error = exc
            finally:
                self.done.set()
        threading.Thread(target=run, name="a2si-view-index", daemon=True).start()


class MapViewSearch:
    """The current map's view index for the Localizer: built once per map and camera, on a
    daemon thread when ``background`` (the node: it stays responsive and stops at once) or in
    the call (offline evaluation), cached in ``cache_dir`` when set. While a background build
    runs, each partial index it offers (its first views, in coverage order) is handed out for
    one search; images meanwhile get "indexing".
    """

    def __init__(self, background: bool):
        self.background = background
        self._lock = threading.Lock()
        self._index: ViewIndex | None = None
        self._pending: _Build | None = None
        # (key, why) of the index that could not be built: not tried again for this map
        self._failed: tuple[str, str] | None = None

    def failed(self, key: str) -> str:
        """Why the index for ``key`` could not be built ('' when it was not tried or worked);
        such a map is not indexed again until a new map comes (``forget``)."""
        with self._lock:
            return self._failed[1] if self._failed and self._failed[0] == key else ""

    def index(self, key: str, build: Callable[..., ViewIndex], cache_dir: str,
              cfg: ViewSearchConfig, cache_mb: float = 0.0) -> tuple[ViewIndex | None, str]:
        """(the index for ``key``, "") when it is ready; (a partial index not searched yet,
        what is happening) while it is built in the background; else (None, what is
        happening). ``build(progress, cancelled, snapshot)`` makes it when neither memory nor
        the cache holds it (``ViewIndex.build``'s callbacks; ``snapshot`` None in the call).
        ``cache_dir``, ``cache_mb``: ``view_index_cache.cached_or_built``'s."""
        with self._lock:
            if self._index is not None and self._index.key == key:
                return self._index, ""
            if self._failed and self._failed[0] == key:
                return None, self._failed[1]
            pending = self._pending if self._pending and self._pending.key == key else None
        if not self.background:
            try:
                index, _ = cached_or_built(cache_dir, key, lambda: build(None, None, None),
                                           cfg, cache_mb)
            except ValueError as exc:              # a map the search cannot afford
                with self._lock:
                    self._failed = (key, f"view search: indexing the map failed: {exc}")
                return None, self._failed[1]
            with self._lock:
                self._index = index
            return index, ""
        if pending is None:
            def job(this: _Build) -> ViewIndex:
                def progress(done: int, total: int) -> None:
                    this.loading = False            # the cached file was not this index's
                    this.progress = (done, total)

                def snapshot(partial: ViewIndex) -> None:
                    this.partial = partial
                return cached_or_built(
                    cache_dir, key, lambda: build(progress, this.cancelled.is_set, snapshot),
                    cfg, cache_mb)[0]
            with self._lock:
                if self._pending is not None:           # another camera's: no longer wanted
                    self._pending.cancelled.set()
                path = cache_path(cache_dir, key)       # known before the thread starts
                self._pending = pending = _Build(key, job, path is not None and path.exists())
        if pending.done.is_set():
            with self._lock:
                if self._pending is pending:
                    self._pending = None
                    if pending.index is not None:
                        self._index = pending.index
            if pending.error is not None:
                why = f"view search: indexing the map failed: {pending.error}"
                with self._lock:
                    if not pending.cancelled.is_set():
                        self._failed = (key, why)
                return None, why
            return pending.index, ""
        done, total = pending.progress
        if pending.loading:
            return None, "view search: loading the map's view index from the cache"
        if not total:
            return None, "view search: indexing the map's views (choosing viewpoints)"
        note = f"view search: indexing the map's views ({done} of {total})"
        with self._lock:
            partial = pending.partial
            if partial is None:
                return None, note
            if partial is pending.handed:
                return None, f"{note}; its first {partial.num_views} were searched"
            pending.handed = partial
        return partial, note

    def forget(self) -> None:
        """A new map: the index goes, and a build in progress stops at its next view."""
        with self._lock:
            if self._pending is not None:
                self._pending.cancelled.set()
            self._index, self._pending, self._failed = None, None, None

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop a build in progress and wait for it (its current view, < 1 s): the node
        calls this before it goes, so no thread of it runs while Python shuts down."""
        with self._lock:
            pending = self._pending
        self.forget()
        if pending is not None:
            pending.done.wait(timeout_s)
