"""``a2si-synth``: procedural indoor RGB-D sequences rendered by open3d ray casting.

    a2si-synth --layout 7scenes|rgbdv2 --seed S --frames N --out DIR
               [--scene NAME|NUMBER] [--sequence K] [--split train|test] [--no-noise]

A room (floor, ceiling, four painted walls) holds furniture-like boxes and cylinders with
clutter on top, counters along the walls, and wall fixtures that stand out from the wall:
framed panels, cabinets, shelves with objects. Every surface carries a solid (3-D) procedural
texture evaluated in the object's own frame, so appearance is tied to geometry and identical
from every view:
high-contrast blobs, tiles with grout, planks, stripes, dots (some repetitive on purpose) and
plain, textureless surfaces; the strong textures sit on things with relief, not on the flat
walls. Shading is Lambertian under a fixed ceiling light, view independent. The camera
follows a smooth hand-held path (slow orbit, wandering gaze, small tremor) at 640x480 with the
dataset's intrinsics.

Noise model (on by default): Kinect-like depth noise sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2 m,
dropout at grazing incidence and beyond 4.5 m, quantisation to the layout's depth unit; colour
Gaussian noise (sigma 2 DN) and a slow exposure drift. ``noise=False`` renders exact depth
(only quantised), for tests that check geometry to numerical precision.

Output, exactly the raw layouts ``a2si_core.data.readers`` reads:
- 7scenes: DIR/<scene>/seq-KK/frame-XXXXXX.{color.png,depth.png (mm),pose.txt}; with
  ``split`` the sequence is appended to DIR/<scene>/TrainSplit.txt or TestSplit.txt.
- rgbdv2: DIR/imgs/scene_NN/XXXXX-{color,depth}.png (0.1 mm), DIR/pc/NN.pose
  ("qw qx qy qz tx ty tz", world = first camera, as the real files) and DIR/pc/NN.ply (the
  room's surface, coloured, 2.5 cm voxels, in that world frame).
Room layout depends on ``seed`` only, the trajectory on (seed, sequence); the same arguments
give byte-identical files.

Writes are atomic per sequence: the frames are rendered into a hidden sibling folder
(``.seq-KK.partial-PID-*`` / ``.scene_NN.partial-PID-*``, which the readers ignore) that is
renamed into place at the end, and a completion marker (``COMPLETE_MARKER``, the render's
arguments as JSON) is written last: inside the 7-Scenes sequence folder before its rename, as
``pc/NN.a2si-synth.json`` after the RGB-D v2 files. A killed render therefore never leaves a
sequence that looks finished; ``incomplete_sequences`` lists the ones without a marker, and the
next render into the same place removes the partial folders whose process is gone.
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import re
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
from scipy.ndimage import map_coordinates
from tqdm import tqdm

from a2si_core.data.readers import (RGBDV2_DEPTH_SCALE, RGBDV2_K, SEVEN_SCENES_DEPTH_SCALE,
                                    SEVEN_SCENES_K)
from a2si_core.geometry import (invert_transform, make_transform, quaternion_from_rotation,
                                transform_points)

LAYOUTS = ("7scenes", "rgbdv2")
WIDTH, HEIGHT = 640, 480
KINECT_MAX_RANGE = 4.5              # metres; farther returns are dropped (noise model)
GRAZING_COS = 0.08                  # |cos incidence| below this drops the return (noise model)
COLOR_NOISE_DN = 2.0
TEXTURES = ("blobs", "tiles", "planks", "stripes", "dots", "plain")


# ----------------------------------------------------------------------------- textures

def _hash(ix, iy, iz, salt: int) -> np.ndarray:
    """Integer lattice -> pseudo-random float in [0, 1), deterministic."""
    h = ((ix.astype(np.uint64) * np.uint64(73856093))
         ^ (iy.astype(np.uint64) * np.uint64(19349663))
         ^ (iz.astype(np.uint64) * np.uint64(83492791))) ^ np.uint64(salt * 2654435761 % 2 ** 63)
    h ^= h >> np.uint64(13)
    h *= np.uint64(0x5BD1E995)
    h ^= h >> np.uint64(15)
    return (h & np.uint64(0xFFFFFF)).astype(np.float64) / float(0x1000000)


NOISE_GRID = 32                     # lattice cells per noise period


@functools.lru_cache(maxsize=256)
def _noise_grid(salt: int) -> np.ndarray:
    return np.random.default_rng([salt, 0x9015E]).random((NOISE_GRID,) * 3)


def value_noise(p: np.ndarray, salt: int) -> np.ndarray:
    """3-D value noise in [0, 1] at points p (N,3): trilinear on a periodic random lattice
    (spacing 1, period NOISE_GRID)."""
    return map_coordinates(_noise_grid(salt), np.asarray(p, dtype=np.float64).T, order=1,
                           mode="grid-wrap")


def fbm(p: np.ndarray, salt: int, octaves: int = 3) -> np.ndarray:
    total, amp, norm = np.zeros(len(p)), 1.0, 0.0
    for o in range(octaves):
        total += amp * value_noise(p * (2.0 ** o), salt + 101 * o)
        norm += amp
        amp *= 0.5
    return total / norm


@dataclass
class Material:
    """A solid texture: ``kind`` in TEXTURES, a palette (3,3) in [0,1], a scale in metres."""
    kind: str
    palette: np.ndarray
    scale: float
    salt: int
    axis: int = 0                   # orients stripes and planks (object-frame axis)

    def color(self, p: np.ndarray) -> np.ndarray:
        """(N,3) object-frame points -> (N,3) albedo in [0,1]."""
        c0, c1, c2 = self.palette
        q = p / self.scale
        detail = fbm(q * 8.0, self.salt + 7, 2)[:, None]
        if self.kind == "blobs":
            n = fbm(q, self.salt, 3)
            a = np.clip((n - 0.42) / 0.08, 0, 1)[:, None]
            b = np.clip((fbm(q * 2.3, self.salt + 3, 2) - 0.55) / 0.06, 0, 1)[:, None]
            col = c0 * (1 - a) + c1 * a
            col = col * (1 - b) + c2 * b
        elif self.kind == "tiles":
            cell = np.floor(q).astype(np.int64)
            tint = _hash(cell[:, 0], cell[:, 1], cell[:, 2], self.salt)[:, None]
            frac = q - np.floor(q)
            # on a face only two axes vary; the second-smallest distance finds the grout
            edge = np.sort(np.minimum(frac, 1 - frac), axis=1)[:, 1]
            grout = (edge < 0.04)[:, None]
            col = np.where(grout, c2, c0 * (1 - tint) + c1 * tint)
        elif self.kind == "planks":
            across = [i for i in range(3) if i != self.axis]
            plank = np.floor(q[:, across[0]] * 2.0).astype(np.int64)
            tint = _hash(plank, plank * 3 + 1, plank * 7 + 2, self.salt)[:, None]
            grain = fbm(np.stack([q[:, self.axis] * 0.5, q[:, across[0]] * 12.0,
                                  q[:, across[1]] * 12.0], 1), self.salt + 5, 3)[:, None]
            seam = ((q[:, across[0]] * 2.0) % 1.0 < 0.05)[:, None]
            col = np.where(seam, c2, (c0 * (1 - tint) + c1 * tint) * (0.75 + 0.5 * grain))
        elif self.kind == "stripes":
            # an oblique direction, so that stripes cross every face of a box
            x = q @ np.roll([0.8, 0.5, 0.33], self.axis)
            s = np.sin(2 * np.pi * x) + 0.6 * np.sin(2 * np.pi * 3 * x + self.salt % 7)
            a = (s > 0)[:, None]
            col = np.where(a, c0, c1)
        elif self.kind == "dots":
            cell = np.floor(q * 3.0).astype(np.int64)
            frac = q * 3.0 - cell
            jitter = np.stack([_hash(cell[:, 0], cell[:, 1], cell[:, 2], self.salt + k)
                               for k in range(3)], 1) * 0.4 + 0.3
            r = np.sort(np.abs(frac - jitter), axis=1)[:, :2]
            dot = (np.hypot(r[:, 0], r[:, 1]) < 0.22)[:, None]
            col = np.where(dot, c1, c0)
        elif self.kind == "plain":
            col = np.broadcast_to(c0, p.shape).copy()
            detail = 0.5 + 0.1 * (detail - 0.5)           # textureless: almost no detail
        else:
            raise ValueError(f"unknown texture kind '{self.kind}', expected one of {TEXTURES}")
        return np.clip(col * (0.85 + 0.3 * detail), 0, 1)


def _palette(rng) -> np.ndarray:
    """Three well-separated colours: base, contrast (inverse lightness), accent."""
    hsv = np.array([[rng.uniform(0, 180), rng.uniform(60, 220), rng.uniform(150, 240)],
                    [rng.uniform(0, 180), rng.uniform(60, 255), rng.uniform(20, 90)],
                    [rng.uniform(0, 180), rng.uniform(150, 255), rng.uniform(100, 255)]])
    rgb = cv2.cvtColor(hsv.astype(np.uint8)[None], cv2.COLOR_HSV2RGB)[0].astype(np.float64) / 255
    if rng.random() < 0.5:
        rgb[[0, 1]] = rgb[[1, 0]]
    return rgb


def _material(rng, kinds=TEXTURES, scale=(0.08, 0.3)) -> Material:
    kind = str(rng.choice(kinds))
    return Material(kind, _palette(rng), float(rng.uniform(*scale)), int(rng.integers(1, 2 ** 30)),
                    int(rng.integers(0, 3)))


# ----------------------------------------------------------------------------- room

@functools.lru_cache(maxsize=8)
def _ray_grid(fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> np.ndarray:
    """(H*W,3) camera-frame ray directions K^-1 (u, v, 1) of the integer pixel centres."""
    vs, us = np.mgrid[0:height, 0:width]
    return np.stack([(us - cx) / fx, (vs - cy) / fy, np.ones((height, width))], -1).reshape(-1, 3)


@dataclass
class SceneObject:
    mesh: o3d.geometry.TriangleMesh      # in the object frame
    T_room_from_obj: np.ndarray
    material: Material


@dataclass
class Room:
    """Procedural room; coordinates in the room frame (z up, floor at z = 0)."""
    size: np.ndarray                     # (3,) x, y extents and height
    objects: list[SceneObject] = field(default_factory=list)
    light: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        self.scene = o3d.t.geometry.RaycastingScene()
        self.ids = []
        for obj in self.objects:
            m = o3d.geometry.TriangleMesh(obj.mesh)
            m.transform(obj.T_room_from_obj)
            self.ids.append(self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m)))

    def surface_distance(self, points_room: np.ndarray) -> np.ndarray:
        """Unsigned distance (metres) from (N,3) room-frame points to the nearest surface."""
        q = o3d.core.Tensor(np.ascontiguousarray(points_room, dtype=np.float32))
        return self.scene.compute_distance(q).numpy().astype(np.float64)

    def render(self, T_room_from_cam: np.ndarray, K: np.ndarray, width: int = WIDTH,
               height: int = HEIGHT) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact render: (H,W,3) float RGB in [0,1], (H,W) depth z (0 = no hit), (H,W) |cos inc|."""
        d_cam = _ray_grid(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height)
        R, t = T_room_from_cam[:3, :3], T_room_from_cam[:3, 3]
        # einsum rather than matmul: BLAS threads crawl on an oversubscribed CPU
        d_room = np.einsum("ij,kj->ik", d_cam, R)
        rays = np.concatenate([np.broadcast_to(t, d_room.shape), d_room], 1).astype(np.float32)
        hit = self.scene.cast_rays(o3d.core.Tensor(rays))
        t_hit = hit["t_hit"].numpy()
        ok = np.isfinite(t_hit)
        # K^-1 (u, v, 1) has z = 1 in the camera, so t_hit is the depth z
        z = t_hit[ok].astype(np.float64)
        gid = hit["geometry_ids"].numpy()[ok].astype(np.int64)
        normal = hit["primitive_normals"].numpy()[ok].astype(np.float64)
        d_ok = d_room[ok]
        p_room = t + d_ok * z[:, None]
        to_light = self.light - p_room
        dist2 = np.einsum("ij,ij->i", to_light, to_light)
        lambert = np.abs(np.einsum("ij,ij->i", normal, to_light)) / np.sqrt(dist2 + 1e-12)
        shade = 0.45 + 0.7 * lambert * np.clip(6.0 / (dist2 + 3.0), 0, 1.2)
        cos_inc = np.abs(np.einsum("ij,ij->i", normal, d_ok)) / np.linalg.norm(d_ok, axis=1)
        color_ok = np.zeros((len(z), 3))
        id_to_obj = {g: k for k, g in enumerate(self.ids)}
        for g in np.unique(gid):
            sel = gid == g
            obj = self.objects[id_to_obj[int(g)]]
            T_obj = invert_transform(obj.T_room_from_obj)
            local = np.einsum("ij,kj->ik", p_room[sel], T_obj[:3, :3]) + T_obj[:3, 3]
            color_ok[sel] = obj.material.color(local) * shade[sel, None]
        color = np.zeros((height * width, 3))
        depth = np.zeros(height * width)
        inc = np.zeros(height * width)
        color[ok], depth[ok], inc[ok] = color_ok, z, cos_inc
        return (np.clip(color, 0, 1).reshape(height, width, 3), depth.reshape(height, width),
                inc.reshape(height, width))

    def sample_cloud(self, voxel_size: float = 0.025, seed: int = 0) -> o3d.geometry.PointCloud:
        """Coloured surface samples of the whole room (room frame), voxelised."""
        clouds = o3d.geometry.PointCloud()
        for obj in self.objects:
            m = o3d.geometry.TriangleMesh(obj.mesh)
            area = m.get_surface_area()
            n = max(100, int(area / (voxel_size * voxel_size)))
            o3d.utility.random.seed(seed)
            pc = m.sample_points_uniformly(n)
            pts = np.asarray(pc.points)
            pc.colors = o3d.utility.Vector3dVector(obj.material.color(pts))
            pc.transform(obj.T_room_from_obj)
            clouds += pc
        return clouds.voxel_down_sample(voxel_size)


def _box(size, center, yaw=0.0) -> tuple[o3d.geometry.TriangleMesh, np.ndarray]:
    size = np.asarray(size, dtype=np.float64)
    mesh = o3d.geometry.TriangleMesh.create_box(*size)
    mesh.translate(-size / 2)
    c, s = np.cos(yaw), np.sin(yaw)
    return mesh, make_transform([[c, -s, 0], [s, c, 0], [0, 0, 1]], center)


def _clutter(rng, base_xy, top_z, area, count) -> list[SceneObject]:
    """``count`` small boxes and cylinders standing on a horizontal surface at ``top_z`` (room
    frame), within ``area`` (x, y half-extents) around ``base_xy``: the clutter that gives a
    real kitchen's texture its relief."""
    out = []
    for _ in range(count):
        off = np.array([rng.uniform(-1, 1) * area[0], rng.uniform(-1, 1) * area[1]])
        xy = np.asarray(base_xy, dtype=np.float64) + off
        if rng.random() < 0.6:
            size = [rng.uniform(0.08, 0.3), rng.uniform(0.08, 0.3), rng.uniform(0.08, 0.35)]
            mesh, T = _box(size, [xy[0], xy[1], top_z + size[2] / 2], rng.uniform(0, np.pi))
        else:
            r, h = rng.uniform(0.04, 0.12), rng.uniform(0.1, 0.35)
            mesh = o3d.geometry.TriangleMesh.create_cylinder(r, h, resolution=32, split=1)
            T = make_transform(np.eye(3), [xy[0], xy[1], top_z + h / 2])
        out.append(SceneObject(mesh, T, _material(rng, scale=(0.04, 0.15))))
    return out


def make_room(seed: int) -> Room:
    """The room of ``seed``: size, furniture, wall fixtures and materials all drawn from it.

    Strong image texture comes with relief, as in real rooms: walls and ceiling are plain
    paint, and the high-contrast materials sit on things that stand out from them by more
    than a voxel (framed panels, wall cabinets, shelves with objects, furniture with clutter
    on top, counters along the walls). Flat posters on flat walls had no counterpart in a
    geometry-only cloud.
    """
    rng = np.random.default_rng([seed, 0xA251])
    sx, sy, sz = rng.uniform(4.4, 5.8), rng.uniform(4.4, 5.8), rng.uniform(2.5, 3.0)
    objs: list[SceneObject] = []
    wall_t = 0.1
    floor_mat = _material(rng, ("tiles", "planks"), (0.3, 0.6))
    objs.append(SceneObject(*_box([sx, sy, wall_t], [0, 0, -wall_t / 2]), floor_mat))
    objs.append(SceneObject(*_box([sx, sy, wall_t], [0, 0, sz + wall_t / 2]),
                            _material(rng, ("plain",), (0.5, 0.8))))
    walls = [([wall_t, sy, sz], [sx / 2 + wall_t / 2, 0, sz / 2]),
             ([wall_t, sy, sz], [-sx / 2 - wall_t / 2, 0, sz / 2]),
             ([sx, wall_t, sz], [0, sy / 2 + wall_t / 2, sz / 2]),
             ([sx, wall_t, sz], [0, -sy / 2 - wall_t / 2, sz / 2])]
    for size, center in walls:
        objs.append(SceneObject(*_box(size, center), _material(rng, ("plain",), (0.12, 0.4))))
        along = 0 if size[0] > size[1] else 1
        across = 1 - along
        inward = -np.sign(center[across])
        face = center[across] + inward * wall_t / 2          # the wall's room-side plane

        def on_wall(w, depth, h, u, z):
            """A box w wide, ``depth`` out of the wall, h high, centred at u along it, z up."""
            pos = np.array(center, dtype=np.float64)
            pos[along], pos[2] = u, z
            pos[across] = face + inward * depth / 2
            bsize = [w, depth, h] if along == 0 else [depth, w, h]
            return _box(bsize, pos)

        def clutter_on(u, depth, z, half_along, half_across, count):
            """``count`` objects on a surface at height z reaching ``depth`` out of the wall,
            centred at u along it, within those half-extents."""
            mid = np.array(center, dtype=np.float64)[:2]
            mid[along], mid[across] = u, face + inward * depth / 2
            half = [half_along, half_across] if along == 0 else [half_across, half_along]
            return _clutter(rng, mid, z, half, count)

        extent = size[along]
        if rng.random() < 0.75:               # a counter along the wall, clutter on top
            w = extent * rng.uniform(0.4, 0.8)
            depth, h = rng.uniform(0.5, 0.65), rng.uniform(0.8, 0.95)
            u = rng.uniform(-extent / 2 + w / 2, extent / 2 - w / 2)
            top_mat = _material(rng, ("planks", "tiles", "plain", "blobs"), (0.1, 0.3))
            objs.append(SceneObject(*on_wall(w, depth, h, u, h / 2), top_mat))
            objs += clutter_on(u, depth, h, w / 2 - 0.1, depth / 2 - 0.1, int(rng.integers(3, 8)))
        for _ in range(int(rng.integers(4, 8))):
            kind = rng.choice(["panel", "cabinet", "shelf"], p=[0.45, 0.3, 0.25])
            w = rng.uniform(0.4, 1.2)
            u = rng.uniform(-extent / 2 + w / 2 + 0.05, extent / 2 - w / 2 - 0.05)
            if kind == "panel":               # framed picture / notice board, 6-15 cm deep
                h = rng.uniform(0.4, 1.0)
                objs.append(SceneObject(*on_wall(w, rng.uniform(0.06, 0.15), h, u,
                                                 rng.uniform(0.9, sz - 0.3 - h / 2)),
                                        _material(rng, ("blobs", "dots", "stripes"), (0.06, 0.2))))
            elif kind == "cabinet":           # wall cabinet, 25-40 cm deep
                h = rng.uniform(0.4, 0.8)
                objs.append(SceneObject(*on_wall(w, rng.uniform(0.25, 0.4), h, u,
                                                 rng.uniform(1.5, sz - 0.15 - h / 2)),
                                        _material(rng, ("planks", "tiles", "blobs"), (0.1, 0.3))))
            else:                             # shelf board with objects standing on it
                depth, z = rng.uniform(0.22, 0.32), rng.uniform(0.8, 1.8)
                objs.append(SceneObject(*on_wall(w, depth, 0.03, u, z),
                                        _material(rng, ("planks", "plain"), (0.1, 0.3))))
                objs += clutter_on(u, depth, z + 0.015, w / 2 - 0.1, depth / 2 - 0.06,
                                   int(rng.integers(2, 6)))
    # furniture in the ring between the camera's orbit (radius <= 1.1 m) and the walls
    n_boxes, n_cyl = int(rng.integers(7, 12)), int(rng.integers(3, 6))
    for k in range(n_boxes + n_cyl):
        mat = _material(rng)
        if k < n_boxes:
            size = [rng.uniform(0.3, 1.1), rng.uniform(0.3, 1.1), rng.uniform(0.3, 1.3)]
            reach = 0.5 * float(np.hypot(size[0], size[1]))
        else:
            r, h = rng.uniform(0.1, 0.35), rng.uniform(0.4, 1.5)
            reach = r
        ang = rng.uniform(0, 2 * np.pi)
        rad = rng.uniform(1.4 + reach, max(1.4 + reach, min(sx, sy) / 2 - reach - 0.05))
        xy = rad * np.array([np.cos(ang), np.sin(ang)])
        if k < n_boxes:
            mesh, T = _box(size, [xy[0], xy[1], size[2] / 2], rng.uniform(0, np.pi))
            objs.append(SceneObject(mesh, T, mat))
            if rng.random() < 0.7:            # things on top: a box or a few small objects
                if rng.random() < 0.4:
                    top = [size[0] * rng.uniform(0.4, 0.8), size[1] * rng.uniform(0.4, 0.8),
                           rng.uniform(0.15, 0.4)]
                    mesh2, T2 = _box(top, [xy[0], xy[1], size[2] + top[2] / 2],
                                     rng.uniform(0, np.pi))
                    objs.append(SceneObject(mesh2, T2, _material(rng)))
                else:
                    # the box's inscribed disc keeps the clutter on it whatever the yaw
                    half = 0.35 * min(size[0], size[1])
                    objs += _clutter(rng, xy, size[2], [half, half], int(rng.integers(1, 5)))
        else:
            mesh = o3d.geometry.TriangleMesh.create_cylinder(r, h, resolution=48, split=1)
            objs.append(SceneObject(mesh, make_transform(np.eye(3), [xy[0], xy[1], h / 2]), mat))
    return Room(np.array([sx, sy, sz]), objs, light=np.array([0.3, -0.2, sz - 0.2]))


# ----------------------------------------------------------------------------- trajectory

def look_at(position: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """T_room_from_cam of an OpenCV camera at ``position`` looking at ``target`` (room z up)."""
    z = target - position
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    return make_transform(np.stack([x, y, z], 1), position)


def handheld_trajectory(seed: int, sequence: int, frames: int, room: Room) -> list[np.ndarray]:
    """Smooth T_room_from_cam per frame: slow orbit near the room centre, gaze wandering over
    the furniture and walls, and a small tremor (sums of low-frequency sinusoids)."""
    rng = np.random.default_rng([seed, sequence, 0x7A5])
    t = np.arange(frames, dtype=np.float64)

    def wander(amp, periods):
        out = np.zeros(frames)
        for p in periods:
            out += amp * np.sin(2 * np.pi * t / p + rng.uniform(0, 2 * np.pi)) / len(periods)
        return out

    direction = rng.choice([-1.0, 1.0])
    theta = rng.uniform(0, 2 * np.pi) + direction * 2 * np.pi * t / rng.uniform(700, 1000)
    radius = rng.uniform(0.4, 0.75) + wander(0.25, (310, 170))
    height = rng.uniform(1.25, 1.55) + wander(0.12, (260, 90))
    gaze = theta + wander(0.5, (420, 150, 77))
    gaze_r = rng.uniform(1.8, 2.4)
    gaze_z = rng.uniform(0.6, 1.0) + wander(0.35, (230, 110))
    tremor = np.stack([wander(0.006, (23, 11, 7)) for _ in range(3)], 1)
    roll = wander(0.05, (190, 61))
    poses = []
    for i in range(frames):
        pos = np.array([radius[i] * np.cos(theta[i]), radius[i] * np.sin(theta[i]), height[i]])
        pos += tremor[i]
        target = np.array([pos[0] + gaze_r * np.cos(gaze[i]), pos[1] + gaze_r * np.sin(gaze[i]),
                           gaze_z[i]])
        poses.append(look_at(pos, target, roll[i]))
    return poses


# ----------------------------------------------------------------------------- sensor + writers

def kinect_depth_noise(depth: np.ndarray, cos_inc: np.ndarray, rng) -> np.ndarray:
    """Axial noise growing with z^2, dropout at grazing angles and beyond the range."""
    sigma = 0.0012 + 0.0019 * (depth - 0.4) ** 2
    noisy = depth + rng.normal(size=depth.shape) * sigma
    drop = (cos_inc < GRAZING_COS) | (depth > KINECT_MAX_RANGE) | (rng.random(depth.shape) < 0.002)
    return np.where(drop | (depth <= 0), 0.0, noisy)


def encode_depth(depth: np.ndarray, depth_scale: float) -> np.ndarray:
    units = np.round(depth / depth_scale)
    return np.where((units > 0) & (units < 65535), units, 0).astype(np.uint16)


# ----------------------------------------------------------------------------- atomic output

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


def _replace_dir(src: Path, dst: Path) -> None:
    """Rename ``src`` to ``dst``; an existing ``dst`` is first moved aside (as a partial
    folder, so a kill between the renames leaves it to ``remove_stale_partials``)."""
    if dst.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{dst.name}.partial-{os.getpid()}-", dir=dst.parent))
        os.rename(dst, old / dst.name)
        os.rename(src, dst)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(src, dst)


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}-file")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _matrix_text(M: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.10g}" for v in row) + "\n" for row in np.asarray(M))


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


@dataclass
class SynthScene:
    """What ``make_scene`` wrote: its raw root, names, intrinsics and ground-truth geometry."""
    root: Path
    layout: str
    scene: str
    sequence: str
    K: np.ndarray
    T_world_from_cam: list[np.ndarray]
    T_room_from_world: np.ndarray        # dataset world -> room frame (for ``room``)
    room: Room
    seconds: float

    def surface_distance(self, points_world: np.ndarray) -> np.ndarray:
        """Distance (m) of dataset-world points to the rendered surfaces (exact geometry)."""
        return self.room.surface_distance(transform_points(self.T_room_from_world, points_world))


def make_scene(out_dir: str | Path, layout: str = "7scenes", seed: int = 0, frames: int = 50,
               scene: str | int | None = None, sequence: int = 1, split: str | None = None,
               noise: bool = True, progress: bool = False) -> SynthScene:
    """Render one sequence of the room of ``seed`` into ``out_dir`` in the ``layout``.

    scene: 7scenes scene folder name (default "synth") or rgbdv2 scene number (default 1,
    i.e. a training scene; 9-10 val, 11-14 test). sequence: 7scenes seq-KK number (other
    sequences of the same seed share the room). split: 7scenes only, "train"/"test" appends
    the sequence to that split file.
    """
    t0 = time.perf_counter()
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout '{layout}', expected one of {LAYOUTS}")
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    if sequence < 1:
        raise ValueError(f"sequence must be >= 1, got {sequence}")
    if split not in (None, "train", "test"):
        raise ValueError(f"split must be 'train' or 'test', got {split!r}")
    out = Path(out_dir)
    room = make_room(seed)
    poses_room = handheld_trajectory(seed, sequence, frames, room)
    if layout == "7scenes":
        K, scale = SEVEN_SCENES_K.copy(), SEVEN_SCENES_DEPTH_SCALE
        scene_name = "synth" if scene is None else str(scene)
        seq_name = f"seq-{sequence:02d}"
        folder = out / scene_name / seq_name
        T_room_from_world = np.eye(4)
    else:
        if split is not None:
            raise ValueError("rgbdv2 splits follow the scene number; do not pass split")
        K, scale = RGBDV2_K.copy(), RGBDV2_DEPTH_SCALE
        number = 1 if scene is None else int(scene)
        if not 1 <= number <= 99:
            raise ValueError(f"rgbdv2 scene number must be in 1..99, got {number}")
        scene_name = seq_name = f"scene_{number:02d}"
        folder = out / "imgs" / scene_name
        T_room_from_world = poses_room[0].copy()      # world = first camera, as the real poses
    marker = {"layout": layout, "seed": seed, "frames": frames, "scene": scene_name,
              "sequence": sequence, "split": split, "noise": noise}
    T_world_from_room = invert_transform(T_room_from_world)
    poses_world = [T_world_from_room @ T for T in poses_room]
    noise_rng = np.random.default_rng([seed, sequence, 0xD0153])
    gain = 1.0 + 0.04 * np.sin(np.arange(frames) / 37.0 + seed % 11)
    pose_lines = []
    # Rendered beside the final folder and renamed at the end: a kill mid-render leaves only a
    # hidden partial folder, never a sequence with missing frames or default intrinsics. The
    # rename also replaces a previous run's folder whole, so no frame of a longer run survives.
    work = partial_sibling(folder)
    try:
        for i in tqdm(range(frames), desc=f"a2si-synth {layout}", disable=not progress):
            color, depth, cos_inc = room.render(poses_room[i], K)
            if noise:
                depth = kinect_depth_noise(depth, cos_inc, noise_rng)
                color = (color * gain[i] * 255.0
                         + noise_rng.normal(size=color.shape) * COLOR_NOISE_DN)
            else:
                color = color * 255.0
            rgb = np.clip(np.round(color), 0, 255).astype(np.uint8)
            raw_depth = encode_depth(depth, scale)
            if layout == "7scenes":
                stem = work / f"frame-{i:06d}"
                cv2.imwrite(f"{stem}.color.png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
                cv2.imwrite(f"{stem}.depth.png", raw_depth)
                np.savetxt(f"{stem}.pose.txt", poses_world[i], fmt="%.18e")
            else:
                cv2.imwrite(str(work / f"{i:05d}-color.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
                cv2.imwrite(str(work / f"{i:05d}-depth.png"), raw_depth)
                q = quaternion_from_rotation(poses_world[i][:3, :3])
                pose_lines.append(" ".join(f"{v:.12g}" for v in (*q, *poses_world[i][:3, 3])))
        if layout == "7scenes":
            # One camera renders colour and depth: say so, or the reader would register the
            # depth as if it came from the Kinect's separate depth camera. Written before the
            # sequence appears, so no visible sequence ever has the 7-Scenes default K.
            scene_dir = out / scene_name
            _write_atomic(scene_dir / "camera-intrinsics.txt", _matrix_text(K))
            _write_atomic(scene_dir / "color-intrinsics.txt", _matrix_text(K))
            _write_atomic(scene_dir / "depth-to-color.txt", _matrix_text(np.eye(4)))
            _write_atomic(work / COMPLETE_MARKER, json.dumps(marker, sort_keys=True) + "\n")
            _replace_dir(work, folder)
            if split is not None:
                split_file = scene_dir / ("TrainSplit.txt" if split == "train" else "TestSplit.txt")
                lines = split_file.read_text().split() if split_file.is_file() else []
                if f"sequence{sequence}" not in lines:
                    _write_atomic(split_file, "\n".join(lines + [f"sequence{sequence}"]) + "\n")
        else:
            # The scene's files live in two folders: the old marker goes first, the new one is
            # written after the images are in place and the poses and cloud are complete.
            pc_dir = out / "pc"
            pc_dir.mkdir(parents=True, exist_ok=True)
            done = pc_dir / f"{number:02d}{RGBDV2_MARKER_SUFFIX}"
            done.unlink(missing_ok=True)
            _replace_dir(work, folder)
            _write_atomic(pc_dir / f"{number:02d}.pose", "\n".join(pose_lines) + "\n")
            cloud = room.sample_cloud(seed=seed)
            cloud.transform(T_world_from_room)
            ply = pc_dir / f".{number:02d}.partial-{os.getpid()}.ply"   # open3d needs .ply
            try:
                if not o3d.io.write_point_cloud(str(ply), cloud):
                    raise OSError(f"open3d could not write {ply}")
                os.replace(ply, pc_dir / f"{number:02d}.ply")
            finally:
                ply.unlink(missing_ok=True)
            _write_atomic(done, json.dumps(marker, sort_keys=True) + "\n")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return SynthScene(out, layout, scene_name, seq_name, K, poses_world, T_room_from_world, room,
                      time.perf_counter() - t0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="a2si-synth", description=(
        "Render a procedural indoor RGB-D sequence in the raw 7-Scenes or RGB-D Scenes v2 layout."))
    ap.add_argument("--layout", required=True, choices=LAYOUTS)
    ap.add_argument("--seed", type=int, default=0, help="room (and trajectory) seed")
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--out", required=True, help="raw dataset root to write into")
    ap.add_argument("--scene", default=None,
                    help="7scenes scene name (default synth) / rgbdv2 scene number (default 1)")
    ap.add_argument("--sequence", type=int, default=1, help="7scenes sequence number")
    ap.add_argument("--split", choices=("train", "test"), default=None,
                    help="7scenes: add the sequence to TrainSplit.txt / TestSplit.txt")
    ap.add_argument("--no-noise", action="store_true", help="exact depth and colour")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    try:
        res = make_scene(args.out, args.layout, args.seed, args.frames, args.scene,
                         args.sequence, args.split, noise=not args.no_noise,
                         progress=not args.quiet)
    except ValueError as exc:
        print(f"a2si-synth: error: {exc}", file=sys.stderr)
        return 2
    print(f"{args.frames} frames of {res.scene}/{res.sequence} -> {res.root} "
          f"({res.seconds:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
