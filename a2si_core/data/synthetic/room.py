"""The procedural room of ``a2si-synth``: its objects, the open3d ray-casting render and
``make_room`` (size, furniture, wall fixtures and materials drawn from a seed)."""
from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import open3d as o3d

from a2si_core.data.synthetic.photos import PHOTO_SALT, PhotoMaterial, random_photo_material
from a2si_core.data.synthetic.textures import Material, random_material
from a2si_core.geometry import invert_transform, make_transform

WIDTH, HEIGHT = 640, 480
SHADOW_MARGIN = 0.01                # metres; nearer occluders are the surface itself (float32)


@functools.lru_cache(maxsize=8)
def _ray_grid(fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> np.ndarray:
    """(H*W,3) camera-frame ray directions K^-1 (u, v, 1) of the integer pixel centres."""
    vs, us = np.mgrid[0:height, 0:width]
    return np.stack([(us - cx) / fx, (vs - cy) / fy, np.ones((height, width))], -1).reshape(-1, 3)


@dataclass
class SceneObject:
    """One rigid object of a room: its mesh, its pose in the room and its material."""
    mesh: o3d.geometry.TriangleMesh      # in the object frame
    T_room_from_obj: np.ndarray
    material: Material | PhotoMaterial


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
            if obj.material.needs_normals:
                n_local = np.einsum("ij,kj->ik", normal[sel], T_obj[:3, :3])
                color_ok[sel] = obj.material.color(local, n_local) * shade[sel, None]
            else:
                color_ok[sel] = obj.material.color(local) * shade[sel, None]
        color = np.zeros((height * width, 3))
        depth = np.zeros(height * width)
        inc = np.zeros(height * width)
        color[ok], depth[ok], inc[ok] = color_ok, z, cos_inc
        return (np.clip(color, 0, 1).reshape(height, width, 3), depth.reshape(height, width),
                inc.reshape(height, width))

    def projector_shadow(self, T_room_from_cam: np.ndarray, K: np.ndarray, depth: np.ndarray,
                         baseline: float) -> np.ndarray:
        """(H,W) bool: the pixels of ``depth`` (this camera's exact render) whose surface point
        a projector ``baseline`` metres along the camera's +x cannot see: a structured-light
        sensor has no depth there (the shadow beside a foreground edge)."""
        height, width = depth.shape
        d_cam = _ray_grid(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height)
        z = depth.reshape(-1)
        ok = z > 0
        R, t = T_room_from_cam[:3, :3], T_room_from_cam[:3, 3]
        p_room = np.einsum("ij,kj->ik", d_cam[ok] * z[ok, None], R) + t
        origin = R @ np.array([baseline, 0.0, 0.0]) + t
        to_point = p_room - origin
        rays = np.concatenate([np.broadcast_to(origin, to_point.shape), to_point], 1)
        t_hit = self.scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
        # in units of the ray's length: an occluder more than SHADOW_MARGIN in front of the point
        length = np.linalg.norm(to_point, axis=1)
        shadow = np.zeros(height * width, dtype=bool)
        shadow[ok] = t_hit * length < length - SHADOW_MARGIN
        return shadow.reshape(height, width)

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
            if obj.material.needs_normals:       # the normal of the nearest triangle
                mesh_scene = o3d.t.geometry.RaycastingScene()
                mesh_scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
                near = mesh_scene.compute_closest_points(
                    o3d.core.Tensor(pts.astype(np.float32)))
                normals = near["primitive_normals"].numpy().astype(np.float64)
                pc.colors = o3d.utility.Vector3dVector(obj.material.color(pts, normals))
            else:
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
        out.append(SceneObject(mesh, T, random_material(rng, scale=(0.04, 0.15))))
    return out


def make_room(seed: int, photos: Sequence[Path] | None = None, photo_share: float = 0.5,
              photo_jitter: float = 1.0) -> Room:
    """The room of ``seed``: size, furniture, wall fixtures and materials all drawn from it.

    With ``photos`` (``photos.photo_paths``) each surface's material is replaced, with
    probability ``photo_share``, by a crop of one of them (``random_photo_material``, colour
    jitter ``photo_jitter``; low contrast where it replaces plain paint). Those draws come from
    their own generator seeded by ``seed``: the geometry is the procedural room's, and the same
    arguments give the same room.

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
    floor_mat = random_material(rng, ("tiles", "planks"), (0.3, 0.6))
    objs.append(SceneObject(*_box([sx, sy, wall_t], [0, 0, -wall_t / 2]), floor_mat))
    objs.append(SceneObject(*_box([sx, sy, wall_t], [0, 0, sz + wall_t / 2]),
                            random_material(rng, ("plain",), (0.5, 0.8))))
    walls = [([wall_t, sy, sz], [sx / 2 + wall_t / 2, 0, sz / 2]),
             ([wall_t, sy, sz], [-sx / 2 - wall_t / 2, 0, sz / 2]),
             ([sx, wall_t, sz], [0, sy / 2 + wall_t / 2, sz / 2]),
             ([sx, wall_t, sz], [0, -sy / 2 - wall_t / 2, sz / 2])]
    for size, center in walls:
        objs.append(SceneObject(*_box(size, center),
                                random_material(rng, ("plain",), (0.12, 0.4))))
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
            top_mat = random_material(rng, ("planks", "tiles", "plain", "blobs"), (0.1, 0.3))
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
                                        random_material(rng, ("blobs", "dots", "stripes"),
                                                        (0.06, 0.2))))
            elif kind == "cabinet":           # wall cabinet, 25-40 cm deep
                h = rng.uniform(0.4, 0.8)
                objs.append(SceneObject(*on_wall(w, rng.uniform(0.25, 0.4), h, u,
                                                 rng.uniform(1.5, sz - 0.15 - h / 2)),
                                        random_material(rng, ("planks", "tiles", "blobs"),
                                                        (0.1, 0.3))))
            else:                             # shelf board with objects standing on it
                depth, z = rng.uniform(0.22, 0.32), rng.uniform(0.8, 1.8)
                objs.append(SceneObject(*on_wall(w, depth, 0.03, u, z),
                                        random_material(rng, ("planks", "plain"), (0.1, 0.3))))
                objs += clutter_on(u, depth, z + 0.015, w / 2 - 0.1, depth / 2 - 0.06,
                                   int(rng.integers(2, 6)))
    # furniture in the ring between the camera's orbit (radius <= 1.1 m) and the walls
    n_boxes, n_cyl = int(rng.integers(7, 12)), int(rng.integers(3, 6))
    for k in range(n_boxes + n_cyl):
        mat = random_material(rng)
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
                    objs.append(SceneObject(mesh2, T2, random_material(rng)))
                else:
                    # the box's inscribed disc keeps the clutter on it whatever the yaw
                    half = 0.35 * min(size[0], size[1])
                    objs += _clutter(rng, xy, size[2], [half, half], int(rng.integers(1, 5)))
        else:
            mesh = o3d.geometry.TriangleMesh.create_cylinder(r, h, resolution=48, split=1)
            objs.append(SceneObject(mesh, make_transform(np.eye(3), [xy[0], xy[1], h / 2]), mat))
    if photos is not None:
        if not 0.0 <= photo_share <= 1.0:
            raise ValueError(f"photo share must be in [0, 1], got {photo_share}")
        if photo_jitter < 0:
            raise ValueError(f"photo jitter must be >= 0, got {photo_jitter}")
        photo_rng = np.random.default_rng([seed, PHOTO_SALT])
        for obj in objs:
            if photo_rng.random() < photo_share:
                obj.material = random_photo_material(photo_rng, photos,
                                                     obj.material.kind == "plain", photo_jitter)
    return Room(np.array([sx, sy, sz]), objs, light=np.array([0.3, -0.2, sz - 0.2]))
