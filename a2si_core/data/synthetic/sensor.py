"""The sensor models of ``a2si-synth``: depth noise and the depth encoding.

Two depth models (``DEPTH_NOISE``):

- ``simple`` (the default, what every shipped model was trained on): axial Gaussian noise
  sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2 m, dropout at grazing incidence (|cos| < 0.08) and
  beyond 4.5 m, 0.2 % random dropout (``kinect_depth_noise``).
- ``kinect``: a Kinect v1 / structured-light sensor (``structured_light_depth``): lateral
  jitter that makes depth edges ragged, the axial noise of Nguyen et al. 2012 (the same z^2
  term plus their incidence-angle term), disparity quantised to 1/8 px steps (the sensor's
  sub-pixel disparity: steps of z^2 / (8 f b), ~3 mm at 1 m, ~2.6 cm at 3 m), and no depth in
  the projector's shadow beside foreground edges (``Room.projector_shadow``), at pixels beside
  depth jumps (some), at grazing incidence (in blobs, from 70 deg on), nearer than 0.5 m and beyond 4 m.

Colour Gaussian noise of ``COLOR_NOISE_DN`` is applied by ``make_scene``, with the exposure
drift.
"""
from __future__ import annotations

import cv2
import numpy as np

KINECT_MAX_RANGE = 4.5              # metres; farther returns are dropped (noise model)
GRAZING_COS = 0.08                  # |cos incidence| below this drops the return (noise model)
COLOR_NOISE_DN = 2.0
DEPTH_NOISE = ("simple", "kinect")

KINECT_V1_BASELINE = 0.075          # metres from the IR camera to the projector (along +x)
KINECT_V1_DISPARITY_STEP = 1 / 8    # pixels: the sensor's sub-pixel disparity resolution
KINECT_V1_RANGE = (0.5, 4.0)        # metres: no depth nearer or farther
KINECT_V1_GRAZING_DEG = (70.0, 80.0)   # dropout rises from 0 to 1 over these incidence angles
KINECT_V1_LATERAL_PX = 0.5          # std (px) of the pixel jitter that makes edges ragged
KINECT_V1_EDGE_JUMP = 0.05          # a neighbour this much nearer/farther (relative) is an edge
KINECT_V1_EDGE_DROP = 0.5           # probability a pixel beside an edge has no depth
KINECT_V1_SPECKLE = 0.002           # random dropout elsewhere
KINECT_V1_HOLE_PX = 8               # grazing-angle holes come in blobs about this wide


def kinect_depth_noise(depth: np.ndarray, cos_inc: np.ndarray, rng) -> np.ndarray:
    """Axial noise growing with z^2, dropout at grazing angles and beyond the range."""
    sigma = 0.0012 + 0.0019 * (depth - 0.4) ** 2
    noisy = depth + rng.normal(size=depth.shape) * sigma
    drop = (cos_inc < GRAZING_COS) | (depth > KINECT_MAX_RANGE) | (rng.random(depth.shape) < 0.002)
    return np.where(drop | (depth <= 0), 0.0, noisy)


def encode_depth(depth: np.ndarray, depth_scale: float) -> np.ndarray:
    """Depth in metres -> uint16 units of ``depth_scale`` metres; 0 (invalid) where out of range."""
    units = np.round(depth / depth_scale)
    return np.where((units > 0) & (units < 65535), units, 0).astype(np.uint16)


def kinect_axial_sigma(z: np.ndarray, theta: np.ndarray | float = 0.0) -> np.ndarray:
    """Axial depth noise std (m) at depth z (m) and incidence angle theta (rad), Nguyen et al.
    2012: 0.0012 + 0.0019 (z - 0.4)^2 + 0.0001 / sqrt(z) * theta^2 / (pi/2 - theta)^2."""
    theta = np.minimum(theta, np.deg2rad(85.0))
    return (0.0012 + 0.0019 * (z - 0.4) ** 2
            + 0.0001 / np.sqrt(np.maximum(z, 1e-3)) * theta ** 2 / (np.pi / 2 - theta) ** 2)


def _blob_field(rng, shape: tuple[int, int], cell: int) -> np.ndarray:
    """(H,W) smooth random field in [0,1] (uniform values on a grid ``cell`` px apart,
    bilinearly interpolated): thresholding it gives holes in blobs rather than salt noise."""
    height, width = shape
    coarse = rng.random((height // cell + 2, width // cell + 2)).astype(np.float32)
    return cv2.resize(coarse, ((width // cell + 2) * cell, (height // cell + 2) * cell),
                      interpolation=cv2.INTER_LINEAR)[:height, :width].astype(np.float64)


def structured_light_depth(depth: np.ndarray, cos_inc: np.ndarray, rng, fx: float,
                           shadow: np.ndarray | None = None) -> np.ndarray:
    """A Kinect v1 depth image from an exact (H,W) render: depth z (m, 0 = no hit), |cos
    incidence|, the focal length ``fx`` (px) of the disparity, and the projector's ``shadow``
    mask (``Room.projector_shadow``; None = no shadow). Returns metres, 0 where missing."""
    height, width = depth.shape
    valid = depth > 0 if shadow is None else (depth > 0) & ~shadow
    # lateral: every pixel reads a jittered neighbour (nearest), so edges and holes are ragged
    vs, us = np.mgrid[0:height, 0:width]
    vj = np.clip(vs + np.rint(rng.normal(size=depth.shape) * KINECT_V1_LATERAL_PX), 0,
                 height - 1).astype(np.int64)
    uj = np.clip(us + np.rint(rng.normal(size=depth.shape) * KINECT_V1_LATERAL_PX), 0,
                 width - 1).astype(np.int64)
    z = np.where(valid, depth, 0.0)[vj, uj]
    theta = np.arccos(np.clip(cos_inc[vj, uj], 0.0, 1.0))
    ok = z > 0
    noisy = z + rng.normal(size=z.shape) * kinect_axial_sigma(z, theta)
    fb = fx * KINECT_V1_BASELINE
    disparity = fb / np.where(ok & (noisy > 0), noisy, np.inf)
    disparity = np.round(disparity / KINECT_V1_DISPARITY_STEP) * KINECT_V1_DISPARITY_STEP
    quantised = fb / np.where(disparity > 0, disparity, np.inf)
    # a 4-neighbour more than KINECT_V1_EDGE_JUMP away in relative depth (or missing)
    pad = np.pad(z, 1, mode="edge")
    edge = np.zeros(z.shape, dtype=bool)
    for dv, du in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nb = pad[dv:dv + height, du:du + width]
        edge |= np.abs(nb - z) > KINECT_V1_EDGE_JUMP * np.maximum(z, nb)
    lo, hi = np.deg2rad(KINECT_V1_GRAZING_DEG)
    p_grazing = np.clip((theta - lo) / (hi - lo), 0.0, 1.0)
    drop = (~ok | (disparity <= 0) | (z < KINECT_V1_RANGE[0]) | (z > KINECT_V1_RANGE[1])
            | (_blob_field(rng, z.shape, KINECT_V1_HOLE_PX) < p_grazing)
            | (edge & (rng.random(z.shape) < KINECT_V1_EDGE_DROP))
            | (rng.random(z.shape) < KINECT_V1_SPECKLE))
    return np.where(drop, 0.0, quantised)
