"""The view indices' disk cache: one ``<cache key>.npz`` per map, camera and settings in a
folder (``view_index_cache``: by default the user's cache folder), the least recently used
pruned beyond a size. The index itself: ``view_index``.
"""
from __future__ import annotations

import logging
import os
import re
import time
from pathlib import Path
from typing import Callable

from a2si_core.view_index import ViewIndex
from a2si_core.view_search import ViewSearchConfig

log = logging.getLogger(__name__)

# ``view_index_cache``'s value that names the user's cache folder.
DEFAULT_CACHE = "default"
# An index file's name: its cache key (a blake2b digest, 32 hex digits) and .npz; only such
# files are ever pruned from a cache folder.
_INDEX_FILE = re.compile(r"[0-9a-f]{32}\.npz")


def cache_folder(cache_dir: str) -> Path | None:
    """The folder a ``view_index_cache`` value names: None for "", for ``DEFAULT_CACHE`` the
    user's cache ($XDG_CACHE_HOME, else ~/.cache, then a2si/view_index), else the value with
    ~ expanded."""
    if not cache_dir:
        return None
    if cache_dir == DEFAULT_CACHE:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join("~", ".cache")
        return Path(os.path.expanduser(base)) / "a2si" / "view_index"
    return Path(os.path.expanduser(cache_dir))


def cache_path(cache_dir: str, key: str) -> Path | None:
    """Where ``cached_or_built`` keeps the index ``key`` in ``cache_dir`` (a
    ``view_index_cache`` value; None: no cache)."""
    folder = cache_folder(cache_dir)
    return None if folder is None else folder / f"{key}.npz"


def prune_cache(folder: Path, max_mb: float, keep: Path) -> list[Path]:
    """Delete the least recently used index files in ``folder`` (by modification time, which a
    load renews) until they take at most ``max_mb`` MB, never ``keep``; 0 = no limit.
    Returns the deleted paths."""
    if max_mb <= 0:
        return []
    files = []
    for path in folder.iterdir():
        if _INDEX_FILE.fullmatch(path.name) and path != keep:
            try:
                stat = path.stat()
            except OSError:                        # removed meanwhile
                continue
            files.append((stat.st_mtime, stat.st_size, path))
    total = sum(size for _, size, _ in files) + (keep.stat().st_size if keep.exists() else 0)
    deleted = []
    for _, size, path in sorted(files):
        if total <= max_mb * 1e6:
            break
        try:
            path.unlink()
        except OSError as exc:
            log.warning("view index cache: %s not removed: %s", path, exc)
            continue
        total -= size
        deleted.append(path)
    if deleted:
        log.info("view index cache: removed %d least recently used indices (over %g MB)",
                 len(deleted), max_mb)
    return deleted


def cached_or_built(cache_dir: str, key: str, build: Callable[[], ViewIndex],
                    cfg: ViewSearchConfig, max_mb: float = 0.0) -> tuple[ViewIndex, str]:
    """The index from ``cache_dir`` (``<key>.npz``) when it holds it, else built (and saved
    there when ``cache_dir`` is set, the folder then pruned to ``max_mb``: ``prune_cache``).
    Returns (index, how it came: "cache" / "built")."""
    path = cache_path(cache_dir, key)
    if path is not None and path.exists():
        index = ViewIndex.load(path, key, cfg)
        if index is not None:
            try:
                os.utime(path)                     # used now: the last to be pruned
            except OSError:
                pass
            return index, "cache"
    t0 = time.monotonic()
    index = build()
    if path is not None:
        try:
            index.save(path)
            prune_cache(path.parent, max_mb, keep=path)
        except OSError as exc:          # a read-only or full disk costs the cache, not the search
            log.warning("view index not cached at %s: %s", path, exc)
    log.info("view index: %d views in %.1f s", index.num_views, time.monotonic() - t0)
    return index, "built"
