"""Circle losses: values on hand-made cases, masks, gradients."""
import math

import pytest
import torch
import torch.nn.functional as F

from a2si_core.train.losses import (LossConfig, circle_loss, coarse_matching_loss,
                                    feature_distance, fine_matching_loss, sample_pairs,
                                    total_loss)
from a2si_core.train.train import build_parser, config_from_args


def test_feature_distance_range_and_identity():
    a = torch.randn(5, 8)
    d = feature_distance(a, torch.cat([a, -a]))
    assert d.shape == (5, 10)
    assert torch.allclose(torch.diagonal(d[:, :5]), torch.zeros(5), atol=1e-3)
    assert torch.allclose(torch.diagonal(d[:, 5:]), torch.full((5,), 2.0), atol=1e-4)


def test_circle_loss_matches_formula_single_row():
    d = torch.tensor([[0.5, 1.0, 0.3]])
    pos = torch.tensor([[True, False, False]])
    neg = torch.tensor([[False, True, True]])
    g, dp, dn, op, on = 10.0, 0.1, 1.4, 0.1, 1.4
    loss = circle_loss(d, pos, neg, dp, dn, op, on, g)
    # the row term: one positive (0.5), negatives 1.0 and 0.3; columns have no pos+neg pair
    lp = g * (0.5 - op) * (0.5 - dp)
    ln = [g * (on - x) * (dn - x) for x in (1.0, 0.3)]
    expected = math.log1p(math.exp(lp) * sum(math.exp(v) for v in ln)) / g
    assert loss.item() == pytest.approx(expected, rel=1e-5)


def test_circle_loss_prefers_separated_features():
    torch.manual_seed(0)
    x = F.normalize(torch.randn(16, 32), dim=-1)
    pos = torch.eye(16, dtype=torch.bool)
    good = circle_loss(feature_distance(x, x), pos, ~pos, 0.1, 1.4, 0.1, 1.4, 40.0)
    bad = circle_loss(feature_distance(x, torch.roll(x, 1, 0)), pos, ~pos, 0.1, 1.4, 0.1, 1.4, 40.0)
    assert good < bad


def test_circle_loss_no_valid_rows_is_zero_with_grad():
    d = torch.rand(3, 4, requires_grad=True)
    loss = circle_loss(d, torch.zeros(3, 4, dtype=torch.bool), torch.ones(3, 4, dtype=torch.bool),
                       0.1, 1.4, 0.1, 1.4, 40.0)
    assert loss.item() == 0.0
    loss.backward()
    assert d.grad is not None


def test_circle_loss_rejects_shape_mismatch():
    with pytest.raises(ValueError, match="equal 2-D shapes"):
        circle_loss(torch.rand(3, 4), torch.zeros(3, 3, dtype=torch.bool),
                    torch.zeros(3, 4, dtype=torch.bool), 0.1, 1.4, 0.1, 1.4, 40.0)


def test_coarse_loss_uses_overlap_thresholds_and_gradients():
    torch.manual_seed(1)
    cfg = LossConfig()
    img = torch.randn(6, 16, requires_grad=True)
    pcd = torch.randn(5, 16, requires_grad=True)
    ov = torch.zeros(6, 5)
    ov[0, 0] = 0.9
    ov[1, 1] = 0.5
    ov[2, 2] = 0.25          # neither positive nor negative
    loss = coarse_matching_loss(img, pcd, ov, cfg)
    assert torch.isfinite(loss) and loss > 0
    loss.backward()
    assert img.grad.abs().sum() > 0 and pcd.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="overlaps"):
        coarse_matching_loss(img, pcd, torch.zeros(5, 5), cfg)


def test_fine_loss_positive_diagonal_and_ignored_band():
    cfg = LossConfig()
    m = 4
    xyz = torch.tensor([[0.0, 0, 1], [0.5, 0, 1], [0, 0.5, 1], [0.5, 0.5, 1]])
    uv = torch.tensor([[10.0, 10], [60, 10], [10, 60], [60, 60]])
    feats = F.normalize(torch.randn(m, 8), dim=-1)
    aligned = fine_matching_loss(feats, feats, uv, xyz, uv, xyz, cfg)
    shuffled = fine_matching_loss(feats, feats.roll(1, 0), uv, xyz, uv, xyz, cfg)
    assert aligned < shuffled
    with pytest.raises(ValueError, match="pix_xyz"):
        fine_matching_loss(feats, feats, uv, xyz[:, :2], uv, xyz, cfg)


def test_sample_pairs_and_total():
    g = torch.Generator().manual_seed(0)
    idx = sample_pairs(1000, 256, g)
    assert idx.numel() == 256 and idx.unique().numel() == 256
    assert sample_pairs(10, 256, g).tolist() == list(range(10))
    cfg = LossConfig()
    t = total_loss(torch.tensor(1.0), torch.tensor(2.0), None, cfg)
    assert "full" not in t and t["loss"].item() == 3.0
    t = total_loss(torch.tensor(1.0), torch.tensor(2.0), torch.tensor(-0.5), cfg)
    assert t["full"].item() == -0.5 and t["loss"].item() == 2.5


def test_loss_settings_from_the_command_line_reach_the_fine_loss():
    args = build_parser().parse_args(["--run-dir", "x", "--loss", "fine_neg_radius_3d=0.05",
                                      "--loss", "fine_max_pairs=128"])
    cfg = config_from_args(args).loss
    assert cfg.fine_neg_radius_3d == 0.05 and cfg.fine_max_pairs == 128
    assert cfg.fine_pos_radius_3d == LossConfig().fine_pos_radius_3d
    # two GT pixels 7 cm apart: in the default's ignored band (3.75-10 cm), a negative at 5 cm
    xyz = torch.tensor([[0.0, 0, 1], [0.07, 0, 1]])
    uv = torch.tensor([[10.0, 10], [13.0, 10]])
    feats = F.normalize(torch.tensor([[1.0, 0.0], [1.0, 0.2]]), dim=-1)
    default = fine_matching_loss(feats, feats, uv, xyz, uv, xyz, LossConfig())
    tight = fine_matching_loss(feats, feats, uv, xyz, uv, xyz, cfg)
    assert tight > default + 1.0             # the near-identical features are now penalised
    for bad, why in (("nope=1", "unknown loss setting 'nope'"),
                     ("fine_max_pairs=0.5", "expected int"), ("fine_log_scale", "key=value")):
        with pytest.raises(ValueError, match=why):
            config_from_args(build_parser().parse_args(["--run-dir", "x", "--loss", bad]))
