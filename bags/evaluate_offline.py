"""Offline evaluation of ``a2si-bag-eval``: the ``Registrar`` run directly on every synchronised
(image, camera_info, cloud) of the bag, no frame dropped, latency the Registrar's own time.

Results are accepted as the node would (``AcceptanceGate``) with the node's parameters
(``node_parameters``), and map-mode bags are registered the node's way (``MapLocalizer``), so
offline and live count the same frames as registered.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from a2si_core.localization import frustum_mask, global_search, grid_crops, pose_jump
from bags.records import FrameRecord, frame_record, map_from_cloud
from bags.replay import inspect_bag, read_frames, read_static_transforms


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
            value, (default, _, spec, _) = yaml.safe_load(value), PARAMETERS[name]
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
    return params


class MapLocalizer:
    """Map mode offline, the node's way (a2si_ros/register_node.py, its parameters):
    register against the map crop in the frustum of the last accepted estimate; without one
    (or with an empty crop), search grid crops of the map and keep the best registration.
    ``colors`` (N,3) uint8 of the map's points go with every crop, as in the node."""

    def __init__(self, registrar, points: np.ndarray, params: dict,
                 colors: np.ndarray | None = None):
        self.p = params
        self.reg, self.points, self.colors = registrar, points, colors
        self.prior: np.ndarray | None = None
        self.crops: list[np.ndarray] | None = None

    def register(self, image: np.ndarray, K: np.ndarray):
        """Register ``image`` against the crop at the prior, else the best grid crop; None
        when no crop had enough points (a ``RegistrationResult`` otherwise)."""
        p, pts, colors = self.p, self.points, self.colors
        res = None
        if self.prior is not None:
            mask = frustum_mask(pts, self.prior, K, image.shape[:2], p["crop_depth_min"],
                                p["crop_depth_max"], p["crop_margin"])
            if mask.sum() >= p["min_cloud_points"]:
                res = self.reg.register(image, K, pts[mask],
                                        None if colors is None else colors[mask])
        if res is None and p["global_search"]:
            if self.crops is None:
                self.crops = grid_crops(pts, p["global_crop_size"], p["global_stride"],
                                        p["min_cloud_points"], p["global_max_crops"])
            # given the identity index array as its points, global_search hands each crop's
            # indices to the callback, which select the colours as well (as the node does)
            res = global_search(
                lambda idx: self.reg.register(image, K, pts[idx],
                                              None if colors is None else colors[idx]),
                self.crops, np.arange(len(pts)), time.monotonic).result
        return res

    def accept(self, T_cam_from_map: np.ndarray) -> None:
        """An accepted estimate becomes the next prior, as the node's last good estimate."""
        self.prior = T_cam_from_map


class AcceptanceGate:
    """The node's acceptance test (``register_node._rejection``, its parameters):
    enough inliers, a high enough inlier ratio, no implausible jump from the last accepted
    pose in the same cloud frame. Offline applies it so both modes count the same frames as
    registered."""

    def __init__(self, params: dict):
        self.p = params
        self.accepted: tuple[int, np.ndarray, str] | None = None

    def rejection(self, stamp_ns: int, res, cloud_frame: str) -> str:
        """Why the node would reject ``res`` ("" = accepted, and it becomes the reference)."""
        p = self.p
        if res.num_inliers < p["min_inliers"]:
            return f"{res.num_inliers} inliers < min_inliers {p['min_inliers']}"
        if res.inlier_ratio < p["min_inlier_ratio"]:
            return f"inlier ratio {res.inlier_ratio:.3f} < min_inlier_ratio {p['min_inlier_ratio']}"
        ref = self.accepted
        if (ref is not None and ref[2] == cloud_frame
                and (stamp_ns - ref[0]) * 1e-9 <= p["jump_timeout"]):
            dt, dr = pose_jump(ref[1], res.T_cam_from_cloud)
            if p["max_translation_jump"] > 0 and dt > p["max_translation_jump"]:
                return (f"implausible jump of {dt:.2f} m > max_translation_jump "
                        f"{p['max_translation_jump']}")
            if p["max_rotation_jump"] > 0 and dr > p["max_rotation_jump"]:
                return (f"implausible turn of {dr:.1f} deg > max_rotation_jump "
                        f"{p['max_rotation_jump']}")
        self.accepted = (stamp_ns, res.T_cam_from_cloud, cloud_frame)
        return ""


def evaluate_offline(bag: str | Path, checkpoint: str | None = None, device: str = "cpu",
                     progress: bool = True, node_args: list[str] | None = None
                     ) -> list[FrameRecord]:
    """Run the Registrar on every synchronised input of the bag and accept its results as
    the node would (``AcceptanceGate``) with the node's parameters (``node_args``'
    ``-p name:=value`` pairs over its defaults)."""
    params = node_parameters(node_args)
    from a2si_core.registrar import Registrar
    info = inspect_bag(bag)
    static = read_static_transforms(bag)
    reg = Registrar.from_checkpoint(checkpoint, device=device)
    records, t0, localizer, gate = [], None, None, AcceptanceGate(params)
    frames = read_frames(bag, info)
    for i, f in enumerate(tqdm(frames, total=info.num_images, desc="offline", unit="img",
                               disable=not progress)):
        t0 = f.stamp_ns if t0 is None else t0
        start = time.perf_counter()
        colors = f.colors if params["use_cloud_color"] else None
        if info.clouds == "map":
            localizer = localizer or MapLocalizer(reg, f.points, params, colors)
            res = localizer.register(f.image, f.K)
        else:
            res = reg.register(f.image, f.K, f.points, colors)
        latency = (time.perf_counter() - start) * 1e3
        ok = res is not None and res.registered
        reason = "no map crop registered" if res is None else res.reason
        if ok:
            reject = gate.rejection(f.stamp_ns, res, f.cloud_frame)
            if reject:
                ok, reason = False, f"rejected: {reject}"
            elif localizer is not None:
                localizer.accept(res.T_cam_from_cloud)
        records.append(frame_record(i, f, t0, res.T_cam_from_cloud if ok else None,
                                    "registered" if ok else "failed", latency,
                                    int(res.num_inliers) if res is not None else 0, reason,
                                    map_from_cloud(static, f.cloud_frame)))
    return records
