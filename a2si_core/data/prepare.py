"""``a2si-prepare``: raw 7-Scenes / RGB-D Scenes v2 -> fragments + a pair manifest; ``PairDataset``.

    a2si-prepare --dataset 7scenes|rgbdv2 --root RAW --out PREPARED [--split all]
                 [--scenes S ...] [--frames START:END] [--image-stride 25] ...

Output (resumable: fragments are written atomically and reused, each sequence's pair list is
cached with the settings that made it, so a second run with the same arguments does no work)::

    PREPARED/manifest.json                                the pair list (below)
    PREPARED/fragments/<scene>/<seq>/frag-SSSSSS-EEEEEE.ply  float32 xyz (fragment frame) +
                                                          uint8 red/green/blue per point
    PREPARED/cache/<scene>/<seq>.json                     per-sequence pair cache

``manifest.json``: {"format": "a2si-pairs/2", "dataset", "raw_root", "settings", "pairs": [...]}
with one entry per pair: scene, seq, split (train/val/test or null = no official split), name,
image_index, color / depth (paths relative to raw_root), K (3x3, colour camera), depth_scale,
invalid_depth, depth_camera (null, or {K, T_color_from_depth} when depth is registered to colour
on loading, as 7-Scenes), cloud (path relative to the manifest's folder), fragment {start, end,
anchor}, overlap, T_cam_from_cloud (4x4, cloud -> image camera). Fragment frame and overlap: see
``a2si_core.data.fragments``.

``PairDataset`` reads either such a manifest (or its folder) or a raw root directly (pairs are
then computed at construction, in memory or, with ``cache_dir``, through the same resumable
on-disk preparation).

Colour: fragments are fused with the colour of their depth pixels (``fuse_fragment``'s
``with_colors``) and their PLY holds it; a fragment written before colour was stored has
none, and its pairs come with ``colors=None``. Such a folder stays valid (nothing else
changed); prepare into a new ``--out`` to get colour.

Over 400 lines on purpose: the writer of the prepared format (``Preparer``, about 125
lines, and its command line) and its reader (``PairDataset``, about 80) share the manifest
layout, the PLY reader/writer and ``PrepareSettings``; one module keeps that file format
defined in one place."""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
from tqdm import tqdm

from a2si_core.data.fragments import (FRAGMENT_FRAMES, MAX_DEPTH, MIN_OVERLAP, OVERLAP_RADIUS,
                                      VOXEL_SIZE, Fragment, fragment_windows, fuse_fragment,
                                      image_frames, select_pairs)
from a2si_core.data.readers import (DATASETS, SPLITS, DepthCamera, frame_selector, load_color,
                                    load_depth, open_reader, parse_frame_range)

MANIFEST_FORMAT = "a2si-pairs/2"
OVERLAP_PIXEL_STRIDE = 4            # pixels sampled per image when measuring overlap


@dataclass(frozen=True)
class PrepareSettings:
    """Everything that changes the pairs; stored in the manifest and the caches."""
    dataset: str
    image_stride: int = FRAGMENT_FRAMES
    fragment_frames: int = FRAGMENT_FRAMES
    voxel_size: float = VOXEL_SIZE
    min_overlap: float | None = None          # None -> the paper's value for the dataset
    overlap_radius: float = OVERLAP_RADIUS
    max_depth: float = MAX_DEPTH

    def resolved(self) -> "PrepareSettings":
        """These settings checked (ValueError naming the bad one, before any work is done), with
        ``min_overlap`` None replaced by the dataset's paper value."""
        if self.dataset not in DATASETS:
            raise ValueError(f"unknown dataset '{self.dataset}', expected one of {DATASETS}")
        # Checked here, before any output folder is touched, so a typo costs no work.
        for name in ("image_stride", "fragment_frames"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        for name in ("voxel_size", "overlap_radius", "max_depth"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be a finite number > 0 (metres), got {value!r}")
        if self.min_overlap is not None and not 0.0 <= self.min_overlap <= 1.0:
            raise ValueError(f"min_overlap must lie in [0, 1], got {self.min_overlap!r}")
        if self.min_overlap is None:
            return PrepareSettings(**{**self.__dict__, "min_overlap": MIN_OVERLAP[self.dataset]})
        return self

    def as_dict(self) -> dict:
        """The resolved settings as a plain dict (the manifest's and caches' record of them)."""
        return dict(self.resolved().__dict__)

    def fragment_key(self) -> str:
        """Fragments depend only on these; the key names their folder's settings file."""
        d = self.as_dict()
        # "frame": fragment clouds live in their anchor colour camera's frame (7-Scenes depth
        # registered to colour since format 2); older folders hold depth-camera fragments.
        keys = ("fragment_frames", "voxel_size", "max_depth")
        return json.dumps({"frame": "color/2", **{k: d[k] for k in keys}}, sort_keys=True)


def _atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_cloud(path: Path, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """float32 (N,3) points and optional uint8 (N,3) RGB -> binary PLY (``red``/``green``/
    ``blue`` uchar properties), atomically (a crash never leaves a half-written cloud)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.ply")
    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(points, np.float32)))
    if colors is not None:
        if colors.dtype != np.uint8 or colors.shape != (len(points), 3):
            raise ValueError(f"cloud colours must be uint8 (N,3) for {len(points)} points, got "
                             f"{colors.dtype} {colors.shape}")
        cloud.point.colors = o3d.core.Tensor(np.ascontiguousarray(colors))
    if not o3d.t.io.write_point_cloud(str(tmp), cloud):
        raise ValueError(f"could not write point cloud {tmp}")
    os.replace(tmp, path)


def read_cloud(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """PLY -> (N,3) float32 points and (N,3) uint8 RGB, or None where the file has no colour."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"point cloud '{path}' does not exist")
    cloud = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in cloud.point:
        return np.zeros((0, 3), np.float32), None
    points = cloud.point.positions.numpy().astype(np.float32, copy=False)
    if "colors" not in cloud.point:
        return points, None
    colors = cloud.point.colors.numpy()
    if colors.dtype != np.uint8:
        raise ValueError(f"point cloud '{path}' has {colors.dtype} colours; a2si-prepare "
                         f"writes uint8")
    return points, colors


def _rel(path: Path, root: Path) -> str:
    return os.path.relpath(Path(path).resolve(), root.resolve())


class Preparer:
    """Builds fragments and pairs for a reader's sequences, on disk (``out``) or in memory."""

    def __init__(self, settings: PrepareSettings, out: str | Path | None = None,
                 progress: bool = True):
        self.settings = settings.resolved()
        self.out = None if out is None else Path(out)
        self.progress = progress
        self.memory: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}  # ref: points, colours
        self.stats = {"fragments_built": 0, "fragments_reused": 0, "sequences_computed": 0,
                      "sequences_reused": 0, "pairs": 0}

    def _check_out_settings(self) -> None:
        path = self.out / "fragments" / "settings.json"
        key = self.settings.fragment_key()
        if path.is_file():
            if path.read_text() != key:
                raise ValueError(f"{self.out} holds fragments made with other settings "
                                 f"({path.read_text()}); choose another --out")
        else:
            _atomic_write_text(path, key)

    def cloud_path(self, frag_name: tuple[str, str, int, int]) -> Path:
        """Where the fragment (scene, seq, start, end) is written: ``out/fragments/<scene>/<seq>/
        frag-<start>-<end>.ply``."""
        scene, seq, start, end = frag_name
        return self.out / "fragments" / scene / seq / f"frag-{start:06d}-{end:06d}.ply"

    def _fragment(self, window, bar) -> tuple[str, dict]:
        first, last = window[0], window[-1]
        key = (first.scene, first.seq, first.index, last.index)
        anchor = window[len(window) // 2]
        info = {"start": first.index, "end": last.index, "anchor": anchor.index}
        if self.out is not None:
            path = self.cloud_path(key)
            if path.is_file():
                self.stats["fragments_reused"] += 1
            else:
                fragment = self._fuse(window)
                write_cloud(path, fragment.points, fragment.colors)
                self.stats["fragments_built"] += 1
            ref = _rel(path, self.out)
        else:
            ref = f"{first.scene}/{first.seq}/frag-{first.index:06d}-{last.index:06d}"
            if ref not in self.memory:
                fragment = self._fuse(window)
                self.memory[ref] = (fragment.points, fragment.colors)
                self.stats["fragments_built"] += 1
        bar.update(1)
        return ref, info

    def _fuse(self, window) -> Fragment:
        return fuse_fragment(window, self.settings.voxel_size, self.settings.max_depth,
                             with_colors=True)

    def _load_fragment(self, ref: str, window) -> Fragment:
        points, colors = read_cloud(self.out / ref) if self.out is not None else self.memory[ref]
        anchor = window[len(window) // 2]
        return Fragment(anchor.scene, anchor.seq, window[0].index, window[-1].index,
                        anchor.index, anchor.T_world_from_cam.copy(), points, colors)

    def sequence_pairs(self, seq, reader_root: Path, bar) -> list[dict]:
        """Manifest entries of one sequence (cached on disk when ``out`` is set)."""
        s = self.settings
        windows = fragment_windows(seq.frames, s.fragment_frames)
        images = image_frames(seq.frames, s.image_stride)
        cache_key = hashlib.sha1(json.dumps(
            {"settings": s.as_dict(), "frames": [f.index for f in seq.frames],
             "root": str(reader_root.resolve()),
             "cameras": [seq.frames[0].K.tolist(), _depth_camera_entry(seq.frames[0])]},
            sort_keys=True).encode()).hexdigest()
        cache = (self.out / "cache" / seq.scene / f"{seq.name}.json") if self.out else None
        if cache is not None and cache.is_file():
            cached = json.loads(cache.read_text())
            if cached.get("key") == cache_key and all(
                    (self.out / p["cloud"]).is_file() for p in cached["pairs"]):
                self.stats["sequences_reused"] += 1
                self.stats["fragments_reused"] += len(windows)
                bar.update(len(windows))
                return cached["pairs"]
        refs = [self._fragment(w, bar) for w in windows]
        fragments = [self._load_fragment(ref, w) for (ref, _), w in zip(refs, windows)]
        found = select_pairs(images, fragments, s.min_overlap, s.overlap_radius,
                             OVERLAP_PIXEL_STRIDE, s.max_depth)
        entries = []
        for p in found:
            f, (ref, info) = p["image"], refs[p["fragment"]]
            entries.append({
                "scene": seq.scene, "seq": seq.name, "split": seq.split,
                "name": (f"{seq.name}/frame-{f.index:06d}"
                         f"~frag-{info['start']:06d}-{info['end']:06d}"),
                "image_index": f.index, "color": _rel(f.color_path, reader_root),
                "depth": _rel(f.depth_path, reader_root), "K": f.K.tolist(),
                "depth_scale": f.depth_scale, "invalid_depth": list(f.invalid_depth),
                "depth_camera": _depth_camera_entry(f), "cloud": ref, "fragment": info,
                "overlap": p["overlap"],
                "T_cam_from_cloud": p["T_cam_from_cloud"].tolist()})
        self.stats["sequences_computed"] += 1
        if cache is not None:
            _atomic_write_text(cache, json.dumps({"key": cache_key, "pairs": entries}))
        return entries

    def run(self, reader) -> dict:
        """Every sequence of ``reader`` -> the manifest dict (written when ``out`` is set)."""
        sequences = list(reader.sequences())
        if not sequences:
            raise ValueError(f"no {reader.dataset} sequences under '{reader.root}' for split "
                             f"'{reader.split}' (check the layout, --scenes and --frames)")
        if self.out is not None:        # only now: a bad root leaves no output folder behind
            self._check_out_settings()
        total = sum(len(seq.frames) // self.settings.fragment_frames for seq in sequences)
        pairs = []
        with tqdm(total=total, desc=f"{reader.dataset} fragments", unit="frag",
                  disable=not self.progress) as bar:
            for seq in sequences:
                pairs += self.sequence_pairs(seq, reader.root, bar)
        self.stats["pairs"] = len(pairs)
        manifest = {"format": MANIFEST_FORMAT, "dataset": reader.dataset,
                    "raw_root": str(reader.root.resolve()), "settings": self.settings.as_dict(),
                    "pairs": pairs}
        if self.out is not None:
            _atomic_write_text(self.out / "manifest.json", json.dumps(manifest, indent=1))
        return manifest


def _depth_camera_entry(frame) -> dict | None:
    cam = frame.depth_camera
    return None if cam is None else {"K": cam.K.tolist(),
                                     "T_color_from_depth": cam.T_color_from_depth.tolist()}


def _depth_camera(entry: dict | None) -> DepthCamera | None:
    return None if entry is None else DepthCamera(np.asarray(entry["K"], dtype=np.float64),
                                                  np.asarray(entry["T_color_from_depth"],
                                                             dtype=np.float64))


def prepare(dataset: str, root: str | Path, out: str | Path, split: str = "all", scenes=None,
            frames=None, progress: bool = True, **settings) -> dict:
    """Python form of ``a2si-prepare``; returns the work statistics and the pair count.

    ``settings``: image_stride, fragment_frames, voxel_size, min_overlap, overlap_radius,
    max_depth (see ``PrepareSettings``). Returns {"fragments_built", "fragments_reused",
    "sequences_computed", "sequences_reused", "pairs", "manifest": path, "seconds"}.
    """
    t0 = time.perf_counter()
    prep = Preparer(PrepareSettings(dataset, **settings), out, progress)
    prep.run(open_reader(dataset, root, split=split, scenes=scenes, frames=frames))
    return {**prep.stats, "manifest": str(Path(out) / "manifest.json"),
            "seconds": time.perf_counter() - t0}


def load_manifest(path: str | Path) -> tuple[dict, Path]:
    """manifest.json (or its folder) -> (manifest, folder); format errors name the file."""
    path = Path(path)
    if path.is_dir():
        path = path / "manifest.json"
    if not path.is_file():
        raise ValueError(f"no manifest at '{path}' (run a2si-prepare first)")
    manifest = json.loads(path.read_text())
    if manifest.get("format") != MANIFEST_FORMAT:
        raise ValueError(f"{path} is not an {MANIFEST_FORMAT} manifest")
    for i, p in enumerate(manifest["pairs"]):
        missing = {"scene", "name", "color", "depth", "K", "cloud", "T_cam_from_cloud",
                   "overlap"} - set(p)
        if missing:
            raise ValueError(f"{path}: pair {i} lacks {sorted(missing)}")
    return manifest, path.parent


@dataclass
class PairSample:
    """One image / point-cloud pair. ``depth`` is for supervision and metrics only."""
    scene: str
    name: str
    image: np.ndarray               # HxWx3 uint8 RGB
    depth: np.ndarray               # HxW float32 metres, 0 invalid (the image's GT depth)
    K: np.ndarray                   # (3,3)
    points: np.ndarray              # (N,3) float32, cloud (fragment) frame
    T_cam_from_cloud: np.ndarray    # (4,4) ground truth
    overlap: float
    seq: str = ""
    image_index: int = -1           # frame index of the image in its sequence
    fragment_frames: tuple[int, int] | None = None  # cloud's (first, last) frame; None: unknown
    # (N,3) uint8 RGB per point (mean colour of the depth pixels fused into it), or None: the
    # cloud has no colour (e.g. a fragment prepared before colour was stored)
    colors: np.ndarray | None = None


class PairDataset:
    """Map-style dataset of ``PairSample`` (works with ``torch.utils.data.DataLoader``).

    source: a manifest.json, a prepared folder holding one, or a raw dataset root (then
    ``dataset`` is required and the pairs are computed now, with a progress bar).
    split: 'train' | 'val' | 'test' | 'all' (pairs without an official split are in every split).
    frames: keep pairs whose image and whole fragment lie in this frame-index selection
    (range, slice, (start, end) or ints), e.g. range(0, 450) for training on redkitchen.
    scenes: scene names to keep. image_stride and the other preparation settings apply to a raw
    root; with a manifest they must match it (None = the manifest's). raw_root overrides the
    manifest's raw_root (raw data moved). cache_dir: prepare a raw root on disk (resumable).
    """

    def __init__(self, source: str | Path, dataset: str | None = None, split: str = "all",
                 image_stride: int | None = None, frames=None, scenes=None,
                 min_overlap: float | None = None, voxel_size: float | None = None,
                 fragment_frames: int | None = None, max_depth: float | None = None,
                 overlap_radius: float | None = None, raw_root: str | Path | None = None,
                 cache_dir: str | Path | None = None, progress: bool = True):
        if split not in SPLITS:
            raise ValueError(f"unknown split '{split}', expected one of {SPLITS}")
        source = Path(source)
        requested = {k: v for k, v in dict(image_stride=image_stride, min_overlap=min_overlap,
                                           voxel_size=voxel_size, fragment_frames=fragment_frames,
                                           max_depth=max_depth,
                                           overlap_radius=overlap_radius).items() if v is not None}
        is_manifest = source.suffix == ".json" or (source / "manifest.json").is_file()
        if is_manifest:
            manifest, self.base = load_manifest(source)
            if dataset is not None and dataset != manifest["dataset"]:
                raise ValueError(f"manifest {source} is {manifest['dataset']}, not {dataset}")
            for k, v in requested.items():
                if manifest["settings"].get(k) != v:
                    raise ValueError(f"manifest {source} was prepared with {k}="
                                     f"{manifest['settings'].get(k)}, not {v}")
            self.memory = None
        else:
            if dataset is None:
                raise ValueError(f"'{source}' is not a manifest; pass dataset= to read it raw")
            prep = Preparer(PrepareSettings(dataset, **requested), cache_dir, progress)
            manifest = prep.run(open_reader(dataset, source, split=split, scenes=scenes,
                                            frames=frames))
            self.base = Path(cache_dir) if cache_dir is not None else None
            self.memory = prep.memory if cache_dir is None else None
        self.dataset = manifest["dataset"]
        self.settings = manifest["settings"]
        self.raw_root = Path(raw_root) if raw_root is not None else Path(manifest["raw_root"])
        keep = frame_selector(frames)
        scene_set = None if scenes is None else set(scenes)
        self.pairs = [p for p in manifest["pairs"]
                      if (split == "all" or p.get("split") in (None, split))
                      and (scene_set is None or p["scene"] in scene_set)
                      and keep(p["image_index"]) and keep(p["fragment"]["start"])
                      and keep(p["fragment"]["end"])]

    def __len__(self) -> int:
        return len(self.pairs)

    def load_cloud(self, pair: dict) -> tuple[np.ndarray, np.ndarray | None]:
        """A pair's cloud: (N,3) float32 points, (N,3) uint8 colours or None."""
        if self.memory is not None:
            return self.memory[pair["cloud"]]
        return read_cloud(self.base / pair["cloud"])

    def __getitem__(self, i: int) -> PairSample:
        if not -len(self.pairs) <= i < len(self.pairs):
            raise IndexError(f"pair {i} out of range ({len(self.pairs)} pairs)")
        p = self.pairs[i]
        K = np.asarray(p["K"], dtype=np.float64)
        points, colors = self.load_cloud(p)
        return PairSample(
            scene=p["scene"], name=p["name"], image=load_color(self.raw_root / p["color"]),
            depth=load_depth(self.raw_root / p["depth"], p["depth_scale"],
                             tuple(p.get("invalid_depth", ())), self.settings.get("max_depth"),
                             _depth_camera(p.get("depth_camera")), K),
            K=K, points=points,
            T_cam_from_cloud=np.asarray(p["T_cam_from_cloud"], dtype=np.float64),
            overlap=float(p["overlap"]), seq=p.get("seq", ""),
            image_index=int(p.get("image_index", -1)),
            fragment_frames=(int(p["fragment"]["start"]), int(p["fragment"]["end"])),
            colors=colors)


def frame_range_arg(text: str) -> slice:
    """``parse_frame_range`` for argparse, so a bad range prints its reason."""
    try:
        return parse_frame_range(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def main(argv=None) -> int:
    """``a2si-prepare``: parse the flags, run ``prepare`` and print its counts; returns the exit
    status (0, or 2 after a ValueError, printed as one line)."""
    ap = argparse.ArgumentParser(prog="a2si-prepare", description=(
        "Turn a raw 7-Scenes or RGB-D Scenes v2 download into image/point-cloud pairs: "
        "25-frame fused fragments (PLY) and manifest.json. Resumable."))
    ap.add_argument("--dataset", required=True, choices=DATASETS)
    ap.add_argument("--root", required=True, help="raw dataset root (see docs/data.md)")
    ap.add_argument("--out", required=True, help="output folder (fragments/, manifest.json)")
    ap.add_argument("--split", default="all", choices=SPLITS)
    ap.add_argument("--scenes", nargs="*", default=None, help="scene names to keep")
    ap.add_argument("--frames", type=frame_range_arg, default=None, metavar="START:END",
                    help="frame-index range, END exclusive (e.g. 0:450)")
    ap.add_argument("--image-stride", type=int, default=FRAGMENT_FRAMES,
                    help="one image every N frames (paper: 25)")
    ap.add_argument("--fragment-frames", type=int, default=FRAGMENT_FRAMES,
                    help="depth frames fused per fragment (paper: 25)")
    ap.add_argument("--voxel-size", type=float, default=VOXEL_SIZE, help="metres (2.5 cm)")
    ap.add_argument("--min-overlap", type=float, default=None,
                    help="pair threshold (default: 0.5 for 7scenes, 0.3 for rgbdv2)")
    ap.add_argument("--overlap-radius", type=float, default=OVERLAP_RADIUS, help="metres")
    ap.add_argument("--max-depth", type=float, default=MAX_DEPTH, help="metres")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    try:
        stats = prepare(args.dataset, args.root, args.out, split=args.split, scenes=args.scenes,
                        frames=args.frames, progress=not args.quiet,
                        image_stride=args.image_stride, fragment_frames=args.fragment_frames,
                        voxel_size=args.voxel_size, min_overlap=args.min_overlap,
                        overlap_radius=args.overlap_radius, max_depth=args.max_depth)
    except ValueError as exc:
        print(f"a2si-prepare: error: {exc}", file=sys.stderr)
        return 2
    print(f"{stats['pairs']} pairs -> {stats['manifest']} "
          f"(fragments built {stats['fragments_built']}, reused {stats['fragments_reused']}; "
          f"sequences computed {stats['sequences_computed']}, reused {stats['sequences_reused']}; "
          f"{stats['seconds']:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
