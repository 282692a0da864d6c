"""Where training and evaluation pairs come from: a ``--data SPEC`` and ``--frames`` -> pairs.

A SPEC is ``7scenes:ROOT`` / ``rgbdv2:ROOT`` (a raw dataset root), ``synthetic:DIR`` (a folder
written by ``a2si-synth``, either layout) or a prepared manifest (file or folder). Frames are
``START:END[,START:END...]`` (END exclusive). ``a2si-train`` and ``a2si-eval`` both read their
data through this module, so both select the same pairs for the same arguments.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from a2si_core.data.prepare import PairDataset, load_manifest
from a2si_core.data.readers import open_reader, parse_frame_range

RAW_KINDS = ("7scenes", "rgbdv2", "synthetic")


def parse_frames(text: str | None) -> list[range] | None:
    """'START:END[,START:END...]' -> ranges (END exclusive); None -> None.

    Several ranges select their union, e.g. '0:275,475:600' to train around a held-out
    stretch; each range is prepared on its own, so no fragment straddles a gap.
    """
    if text is None:
        return None
    try:
        parts = [parse_frame_range(part, open_ends=False) for part in text.split(",")]
    except ValueError as exc:
        raise ValueError(f"frames '{text}' (START:END[,START:END...]): {exc}") from None
    ranges = sorted((range(s.start, s.stop) for s in parts), key=lambda r: r.start)
    for a, b in zip(ranges, ranges[1:]):
        if b.start < a.stop:
            raise ValueError(f"frames '{text}': ranges {a.start}:{a.stop} and "
                             f"{b.start}:{b.stop} overlap")
    return ranges


def synthetic_layout(root: str | Path) -> str:
    """Raw layout of an ``a2si-synth`` folder: rgbdv2 when it has imgs/ and pc/, else 7scenes."""
    root = Path(root)
    return "rgbdv2" if (root / "imgs").is_dir() and (root / "pc").is_dir() else "7scenes"


def _raw_spec(spec: str) -> tuple[str, str]:
    """'7scenes:ROOT' / 'rgbdv2:ROOT' / 'synthetic:DIR' -> (reader dataset, existing root)."""
    dataset, root = spec.split(":", 1)
    if dataset == "synthetic":
        dataset = synthetic_layout(root)
    if not Path(root).is_dir():
        raise ValueError(f"data root '{root}' does not exist")
    return dataset, root


def raw_source(spec: str) -> tuple[str, Path]:
    """A SPEC -> (reader dataset, raw root) holding its frames and GT poses; a manifest gives
    its own dataset and raw_root."""
    if spec.split(":", 1)[0] in RAW_KINDS and ":" in spec:
        dataset, root = _raw_spec(spec)
        return dataset, Path(root)
    manifest, _ = load_manifest(spec)
    return manifest["dataset"], Path(manifest["raw_root"])


def open_pairs(spec: str, split: str, frames: str | None, image_stride: int,
               cache_root: Path | None, progress: bool, fragment_frames: int | None = None):
    """One --data entry -> a PairDataset.

    ``dataset:root`` reads a raw 7scenes / rgbdv2 root, or ``synthetic:DIR`` a folder written
    by ``a2si-synth`` (either layout), prepared once into ``cache_root``; anything else is a
    prepared manifest (file or folder). ``fragment_frames`` (raw roots only): depth frames
    fused per cloud (None = the paper's 25).
    """
    ranges = parse_frames(frames)
    raw = ":" in spec and spec.split(":", 1)[0] in ("7scenes", "rgbdv2", "synthetic")
    if ranges is not None and len(ranges) > 1:
        if raw:
            # a shorter root (e.g. a 60-frame synthetic room beside redkitchen) may hold frames
            # of only some of the ranges; a range it has no frames in is not an error
            dataset, root = _raw_spec(spec)
            kept = [r for r in ranges
                    if any(seq.frames for seq in
                           open_reader(dataset, root, split=split, frames=r).sequences())]
            ranges = kept or ranges[:1]     # none: the first one raises the reader's error
        return ConcatPairs([open_pairs(spec, split, f"{r.start}:{r.stop}", image_stride,
                                       cache_root, progress, fragment_frames) for r in ranges])
    rng = ranges[0] if ranges else None
    if raw:
        dataset, root = _raw_spec(spec)
        cache = None
        if cache_root is not None:
            resolved = Path(root).resolve()
            digest = hashlib.sha1(str(resolved).encode()).hexdigest()[:8]
            tag = f"{dataset}-{resolved.name}-{digest}-s{image_stride}-{split}"
            if fragment_frames is not None:
                tag += f"-w{fragment_frames}"
            if rng is not None:
                tag += f"-f{rng.start}-{rng.stop}"
            cache = cache_root / tag
        return PairDataset(root, dataset=dataset, split=split, image_stride=image_stride,
                           frames=rng, cache_dir=cache, progress=progress,
                           fragment_frames=fragment_frames)
    return PairDataset(spec, split=split, frames=rng, progress=progress)


def open_frames(spec: str, split: str, frames: str | None) -> tuple[Path, list]:
    """The raw frames behind one --data entry: (raw root, Sequences). The training maps of
    novel views and map crops are fused from them, so they are exactly the frames the pairs
    may use: the split and --frames ranges, and for a manifest only the frames its pairs'
    fragments and images span (a folder prepared with --frames 0:450 must not bring the
    validation frames of its raw root into a map)."""
    ranges = parse_frames(frames)
    selection = None if ranges is None else sorted(set().union(*ranges))
    covered = None
    if ":" in spec and spec.split(":", 1)[0] in ("7scenes", "rgbdv2", "synthetic"):
        dataset, root = _raw_spec(spec)
    else:
        manifest, _ = load_manifest(spec)
        dataset, root = manifest["dataset"], manifest["raw_root"]
        covered = {}
        for p in manifest["pairs"]:
            if split == "all" or p.get("split") in (None, split):
                span = range(p["fragment"]["start"], p["fragment"]["end"] + 1)
                covered.setdefault((p["scene"], p.get("seq", "")), set()).update(
                    span, [p["image_index"]])
    sequences = []
    for seq in open_reader(dataset, root, split=split, frames=selection).sequences():
        if covered is not None:
            keep = covered.get((seq.scene, seq.name), set())
            seq.frames = [f for f in seq.frames if f.index in keep]
        if seq.frames:
            sequences.append(seq)
    return Path(root), sequences


class ConcatPairs:
    """Several PairDatasets as one index space (no copies)."""

    def __init__(self, parts: list):
        self.parts = [p for p in parts if len(p)]
        self.offsets = np.cumsum([0] + [len(p) for p in self.parts])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def set_epoch(self, epoch: int) -> None:
        """Forwarded to the parts that draw per-epoch samples (``TrainingMix``)."""
        for part in self.parts:
            if hasattr(part, "set_epoch"):
                part.set_epoch(epoch)

    def __getitem__(self, i: int):
        k = int(np.searchsorted(self.offsets, i, side="right") - 1)
        return self.parts[k][i - int(self.offsets[k])]
