"""Atomic output of ``a2si-synth``: hidden partial folders renamed into place, completion
markers written last, and the clean-up of what a killed render left behind."""
from __future__ import annotations

import os
import re
import shutil
import tempfile
from pathlib import Path

COMPLETE_MARKER = "a2si-synth.json"          # 7-Scenes: inside seq-KK, written last
RGBDV2_MARKER_SUFFIX = ".a2si-synth.json"    # RGB-D v2: pc/NN.a2si-synth.json, written last
_PARTIAL = re.compile(r"\.(?P<name>.+)\.partial-(?:(?P<pid>\d+)-)?")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:           # someone else's process: alive
        return True
    return True


def remove_stale_partials(final: Path) -> list[Path]:
    """Remove the ``.NAME.partial-*`` folders beside ``final`` that no live process owns (left
    by a kill, which runs no cleanup); returns what was removed. Folders of a running process
    (its pid is in the name) are left alone, so two writers never delete each other's work."""
    final = Path(final)
    if not final.parent.is_dir():
        return []
    removed = []
    for p in final.parent.iterdir():
        m = _PARTIAL.match(p.name)
        if m is None or m.group("name") != final.name:
            continue
        pid = m.group("pid")
        if pid is not None and _alive(int(pid)):
            continue
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        removed.append(p)
    return removed


def partial_sibling(final: Path) -> Path:
    """A new empty hidden folder ``.NAME.partial-PID-XXXX`` beside ``final`` to build it in
    (same filesystem, so the final ``os.rename`` is atomic); stale ones are removed first."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_partials(final)
    return Path(tempfile.mkdtemp(prefix=f".{final.name}.partial-{os.getpid()}-",
                                 dir=final.parent))


def replace_dir(src: Path, dst: Path) -> None:
    """Rename ``src`` to ``dst``; an existing ``dst`` is first moved aside (as a partial
    folder, so a kill between the renames leaves it to ``remove_stale_partials``)."""
    if dst.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{dst.name}.partial-{os.getpid()}-", dir=dst.parent))
        os.rename(dst, old / dst.name)
        os.rename(src, dst)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(src, dst)


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a hidden sibling renamed over it (never half-written)."""
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}-file")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def incomplete_sequences(root: str | Path) -> list[Path]:
    """The sequence folders under an ``a2si-synth`` root (either layout) that lack their
    completion marker: an interrupted render, or one written before markers existed."""
    root = Path(root)
    if (root / "imgs").is_dir():
        scenes = [p for p in (root / "imgs").iterdir()
                  if p.is_dir() and re.fullmatch(r"scene_\d+", p.name)]
        return sorted(p for p in scenes
                      if not (root / "pc" / f"{p.name[len('scene_'):]}{RGBDV2_MARKER_SUFFIX}")
                      .is_file())
    # 7-Scenes: the root is one scene (seq-KK inside) or holds scene folders.
    scene_dirs = [root] + [d for d in root.iterdir() if d.is_dir()]
    seqs = [q for d in scene_dirs for q in d.iterdir()
            if q.is_dir() and re.fullmatch(r"seq-\d+", q.name)]
    return sorted(q for q in seqs if not (q / COMPLETE_MARKER).is_file())

