"""Solid (3-D) procedural textures of ``a2si-synth``: value noise, fBm and the ``Material`` kinds.

A texture is evaluated in the object's own frame, so appearance is tied to geometry and
identical from every view.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import ClassVar

import cv2
import numpy as np
from scipy.ndimage import map_coordinates

TEXTURES = ("blobs", "tiles", "planks", "stripes", "dots", "plain")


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
    """Fractal (fBm) noise in [0, 1] at points p (N,3): ``octaves`` of ``value_noise``, each at
    twice the frequency and half the weight of the one before."""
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
    needs_normals: ClassVar[bool] = False   # solid textures need only the points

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


def random_material(rng, kinds=TEXTURES, scale=(0.08, 0.3)) -> Material:
    """A ``Material`` drawn from ``rng``: one of ``kinds``, a palette, a scale in ``scale`` (m)."""
    kind = str(rng.choice(kinds))
    return Material(kind, _palette(rng), float(rng.uniform(*scale)), int(rng.integers(1, 2 ** 30)),
                    int(rng.integers(0, 3)))
