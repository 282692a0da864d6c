"""Offline evaluation of ``a2si-bag-eval``: the ``Registrar`` run directly on every synchronised
(image, camera_info, cloud) of the bag, no frame dropped, latency the time of the per-image call.

Every image goes through ``a2si_core.localizer.Localizer``, the ROS-free per-image policy the
node itself runs, with the node's parameters (``node_parameters``): its acceptance gate, and in
map mode its map index and crops, tracker (the constant-velocity prior, PnP seeded from it,
LOST after ``max_rejections``, the recovery, the global search), smoothing and messages; in
fragment mode the camera <- cloud prior where the bag's /tf_static links the two frames.
Offline and live therefore count the same frames as registered and give the same reasons;
only timing (live drops frames when busy, offline never) separates them.
"""
from __future__ import annotations

import dataclasses
import time
import warnings
from pathlib import Path

from tqdm import tqdm

from a2si_core import frames as a2si_frames
from a2si_core.geometry import invert_transform
from a2si_core.localization import far_outliers
from a2si_core.localizer import NOT_REGISTERED, REGISTERED, Localizer, Outcome
from a2si_core.map_file import read_map_file, read_paint_file, write_map_file
from a2si_core.node_params import base_from_camera, cross_check, normalize_value, pnp_overrides
from a2si_core.tf_tree import TransformTree
from bags.records import FrameRecord, frame_record, map_from_cloud
from bags.replay import (ROUGH_POSE_COVARIANCE, initial_prior, inspect_bag, read_frames,
                         read_static_transforms)

# What a rough initial pose (--initial-pose-error) comes with: RViz's covariance, 0.5 m and
# 15 deg standard deviations.
ROUGH_POSE_UNCERTAINTY = a2si_frames.planar_uncertainty(ROUGH_POSE_COVARIANCE)


def node_parameters(node_args: list[str] | None) -> dict:
    """The node's parameter defaults with the ``-p name:=value`` pairs of ``node_args``
    applied (values parsed as the node's YAML would), so offline runs use the live settings."""
    import yaml
    from a2si_core.node_params import PARAMETERS
    params = {k: v[0] for k, v in PARAMETERS.items()}
    args = list(node_args or [])
    for i, arg in enumerate(args):
        if arg in ("-p", "--param") and i + 1 < len(args) and ":=" in args[i + 1]:
            name, value = args[i + 1].split(":=", 1)
            if name not in params:
                raise ValueError(f"--node-arg: register_node has no parameter '{name}'")
            value = normalize_value(name, yaml.safe_load(value))
            default, _, spec, _ = PARAMETERS[name]
            if isinstance(default, bool) != isinstance(value, bool) or not isinstance(
                    value, (type(default), int) if isinstance(default, float) else type(default)):
                raise ValueError(f"--node-arg: {name} must be of type {type(default).__name__}, "
                                 f"got {value!r}")
            if isinstance(spec, tuple) and isinstance(spec[0], str) and value not in spec:
                raise ValueError(f"--node-arg: {name} must be one of {spec}, got {value!r}")
            if (isinstance(spec, tuple) and not isinstance(spec[0], str)
                    and not spec[0] <= value <= spec[1]):
                raise ValueError(f"--node-arg: {name}={value!r} is outside [{spec[0]}, {spec[1]}]")
            params[name] = value
    name, problem = cross_check(params)
    if problem:
        raise ValueError(f"--node-arg: {problem}")
    return params


def evaluate_offline(bag: str | Path, checkpoint: str | None = None, device: str = "cpu",
                     progress: bool = True, node_args: list[str] | None = None,
                     initial_pose: bool = False,
                     initial_pose_error: tuple[float, float] = (0.0, 0.0)) -> list[FrameRecord]:
    """Run every synchronised input of the bag through the node's ``Localizer`` (fragment or
    map mode from the bag's clouds, as ``a2si-bag-eval --live`` starts the node) with the
    node's parameters (``node_args``' ``-p name:=value`` pairs over its defaults, the
    ``pnp_*`` overrides included). ``initial_pose`` (map bags): the first image's true pose
    is the localizer's prior before the first image, as the node's prior topic makes it;
    ``initial_pose_error`` (metres, degrees) moves and turns it (``replay.initial_prior``),
    and the prior then carries ``ROUGH_POSE_UNCERTAINTY``, as an /initialpose would.
    The node's map files are honoured as the node does (a2si_ros/map_io.py): ``map_file``,
    the localizer's map instead of the bag's (in the bag's map frame; the poses are still
    scored on the bag's map), ``map_paint_file``, an earlier run's paint on a map without
    colours, and ``painted_map_file``, written after the run (a warning when nothing was
    painted)."""
    params = node_parameters(node_args)
    from a2si_core.registrar import InputError
    info = inspect_bag(bag)
    static = read_static_transforms(bag)
    map_mode = info.clouds == "map"
    files = [name for name in ("map_file", "map_paint_file", "painted_map_file") if params[name]]
    if files and not map_mode:
        raise ValueError(f"bag '{bag}' has no map: {', '.join(files)} are map mode's")
    file_map = _read_map(params["map_file"], "map_file", read_map_file)
    paint = _read_map(params["map_paint_file"], "map_paint_file", read_paint_file)
    params["mode"] = "map" if map_mode else "fragment"    # as node_command sets it
    localizer = _node_localizer(params, map_mode, checkpoint, device)
    # fragment mode: the node registers in the camera's frame when TF links it to the cloud's
    # (TransformTree.camera_from_cloud over its TF buffer); offline the bag's /tf_static gives that link (a dynamic
    # /tf link, odometry, is not replayed here: such a frame registers as without a prior)
    tree = TransformTree()
    for (parent, child), T in static.items():
        try:
            tree.set(parent, child, T, 0, static=True)
        except ValueError as exc:     # the node's TF callback skips such a transform too
            warnings.warn(f"/tf_static: {exc}; skipped")
    if initial_pose:
        _, T_map_from_cam = initial_prior(bag, info, initial_pose_error)
        if any(initial_pose_error):
            # a rough pose comes with its uncertainty, as RViz's 2D Pose Estimate sends one
            localizer.set_prior(invert_transform(T_map_from_cam), ROUGH_POSE_UNCERTAINTY,
                                base_from_camera(params))
        else:
            localizer.set_prior(invert_transform(T_map_from_cam))
    records, t0, map_points = [], None, None
    frames = read_frames(bag, info)
    for i, f in enumerate(tqdm(frames, total=info.num_images, desc="offline", unit="img",
                               disable=not progress)):
        t0 = f.stamp_ns if t0 is None else t0
        colors = f.colors if params["use_cloud_color"] else None
        if map_mode and f.points is not map_points:
            map_points = f.points
            points = f.points
            if file_map is not None:
                points, colors = file_map[0], file_map[1] if params["use_cloud_color"] else None
            _take_map(localizer, points, colors, f.cloud_frame,
                      None if colors is not None else paint)
        start = time.perf_counter()
        try:
            out = localizer.localize(f.image, f.K, f.stamp_ns, f.points, f.cloud_frame, colors,
                                     None if map_mode else tree.camera_from_cloud(f.image_frame, f.cloud_frame))
        except InputError as exc:     # the node reports such a pair and carries on
            localizer.on_failure()
            out = Outcome(NOT_REGISTERED, f"pair: refused by the registrar: {exc}")
        latency = (time.perf_counter() - start) * 1e3
        ok = out.status == REGISTERED
        inliers = int(out.res.num_inliers) if out.res is not None else 0
        records.append(frame_record(i, f, t0, out.T_cam_from_cloud if ok else None,
                                    "registered" if ok else "failed", latency, inliers,
                                    "" if ok else out.message,
                                    map_from_cloud(static, f.cloud_frame)))
    if params["painted_map_file"]:
        _save_painted(localizer, params["painted_map_file"])
    return records


def _read_map(path: str, name: str, read):
    """``read(path)`` of the node parameter ``name``'s file, None when unset; its error names
    the parameter."""
    if not path:
        return None
    try:
        return read(path)
    except ValueError as exc:
        raise ValueError(f"{name}: {exc}") from None


def _save_painted(localizer: Localizer, path: str | Path) -> None:
    """Write the localizer's painted map to ``path``; a warning naming why when none."""
    painted = localizer.painted_map()
    if painted is None:
        warnings.warn(f"nothing was painted, so painted_map_file '{path}' is not written: "
                      "painting needs a map without colours (or use_cloud_color:=false) and "
                      "trust_initial_pose:=true with --initial-pose, or map_paint_file")
        return
    points, colors, _, _ = painted
    write_map_file(path, points, colors)


def build_view_index(bag: str | Path, node_args: list[str], checkpoint: str | None = None,
                     device: str = "cpu") -> str:
    """Search the first image of a coloured map bag from nothing, offline, with the node's
    parameters, so that the map's view index is built and kept in ``view_index_cache`` (by
    default the user's cache folder, where the node looks too) before a live replay: the
    node then loads it in about a second instead of indexing for minutes while the replay
    runs. Returns the search's outcome."""
    params = node_parameters(node_args)
    if not params["view_index_cache"]:
        raise ValueError('build_view_index keeps the index in view_index_cache, which is "" '
                         '(none): leave it at its default or name a folder')
    info = inspect_bag(bag)
    if info.clouds != "map":
        raise ValueError(f"bag '{bag}' has no map: the view index is map mode's")
    first = next(iter(read_frames(bag, info)), None)
    if first is None or first.colors is None:
        raise ValueError(f"bag '{bag}' has no image or its map no colours")
    params["mode"] = "map"
    localizer = _node_localizer(params, True, checkpoint, device)
    _take_map(localizer, first.points, first.colors, first.cloud_frame)
    out = localizer.localize(first.image, first.K, first.stamp_ns)
    return out.message


def _node_localizer(params: dict, map_mode: bool, checkpoint: str | None, device: str
                    ) -> Localizer:
    """The node's Localizer over the checkpoint, with the node's PnP overrides."""
    from a2si_core.registrar import Registrar
    reg = Registrar.from_checkpoint(checkpoint, device=device)
    # the Registrar reads cfg.pnp on every call (the node overrides it the same way)
    reg.cfg = dataclasses.replace(reg.cfg, pnp=dataclasses.replace(reg.cfg.pnp,
                                                                   **pnp_overrides(params)))
    return Localizer(reg, params, map_mode)


def _take_map(localizer: Localizer, points, colors, frame: str, paint=None) -> None:
    """A latched map, taken as the node's map callback does: far outliers dropped (from
    ``colors`` too, None for a colourless map); ``paint``: an earlier run's, for a map without
    colours."""
    far = far_outliers(points)
    localizer.set_map(points[~far], None if colors is None else colors[~far], frame, paint)
