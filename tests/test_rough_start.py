"""Registrations around a rough initial pose widen the view step's rendering as the crop is
widened (a2si_core.localizer ``_register_crop`` -> ``Registrar.register(view_widen=...)``):
until a pose is accepted after an /initialpose with a covariance, and never otherwise. The
textured plane of test_map_alignment; the camera at the identity."""
from __future__ import annotations

import re

import numpy as np

from a2si_core import frames
from a2si_core.localizer import REGISTERED
from a2si_core.node_params import defaults
from tests.test_flow_tracking import K, SECOND, _pose, _Registrar, _texture
from tests.test_map_alignment import _colored_plane, _localizer

ROUGH = frames.PlanarUncertainty(0.5, 0.26)          # RViz's 2D Pose Estimate: 0.5 m, 15 deg


class _Recording(_Registrar):
    """Registers at the identity and records each call's ``view_widen``."""

    def __init__(self):
        super().__init__(*[np.eye(4)] * 4)
        self.widths = []

    def register(self, *args, view_widen=0.0, **kwargs):
        self.widths.append(view_widen)
        return super().register(*args, **kwargs)


def _first_registrations(uncertainty, images=2):
    reg = _Recording()
    texture = _texture()
    points, colors = _colored_plane(texture)
    loc = _localizer(reg, flow_tracking=False)          # each image registered
    loc.set_map(points.astype(np.float32), colors, "map")
    loc.set_prior(_pose(0.0, [0.3, 0.0, 0.0]), uncertainty, np.eye(4))
    outs = [loc.localize(np.dstack([texture] * 3), K, SECOND + i * SECOND // 10)
            for i in range(images)]
    return reg, outs


def test_the_rendering_is_widened_as_the_crop_until_a_pose_is_accepted():
    reg, outs = _first_registrations(ROUGH)
    assert all(out.status == REGISTERED for out in outs), [o.message for o in outs]
    margin = float(re.search(r"margin (\d+\.\d+)", outs[0].message).group(1))
    assert abs(reg.widths[0] - margin) < 0.005 and margin > defaults()["crop_margin"]
    # the first pose accepted ends the seed's uncertainty: the next crop is the usual one
    assert reg.widths[1] == 0.0 and "margin" not in outs[1].message


def test_a_prior_without_a_covariance_is_not_widened():
    # (the gate then refuses the identity, 0.3 m from the prior: no covariance widens it)
    reg, outs = _first_registrations(None, images=1)
    assert reg.widths == [0.0] and "margin" not in outs[0].message
