"""Training loop: over-fitting, checkpoint round trip, exact resume, tri-stage driving, export."""
import dataclasses
import json

import numpy as np
import pytest
import torch

from _train import TINY_OVERRIDES, synthetic_pairs
from a2si_core.checkpoint import load_checkpoint, save_checkpoint
from a2si_core.config import apply_overrides, make_config
from a2si_core.geometry import transform_points
from a2si_core.model.a2si import A2SI
from a2si_core.train.train import (AugmentConfig, TrainConfig, Trainer,
                                   augment_pair, main as train_main)


@pytest.fixture(scope="module")
def pairs():
    return synthetic_pairs(2)


def _records(run_dir, kind="train"):
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["kind"] == kind]


def test_overfit_two_pairs_loss_decreases(pairs, tmp_path):
    torch.set_num_threads(1)
    tcfg = TrainConfig(variant="M8", overrides=TINY_OVERRIDES, epochs=1, iters_per_epoch=20,
                       lr=1e-3, augment=AugmentConfig(enabled=False), keep_epoch_checkpoints=False)
    Trainer(tcfg, tmp_path / "run", progress=False, train_data=pairs).run()
    losses = [r["loss"] for r in _records(tmp_path / "run")]
    assert len(losses) == 20
    assert all(np.isfinite(losses))
    first, last = np.mean(losses[:5]), np.mean(losses[-5:])
    assert last < 0.8 * first, (first, last)
    recs = _records(tmp_path / "run")
    assert all(r["gt_pairs"] > 50 and r["positives"] > 0 for r in recs)


def _resume_cfg():
    # epoch 1 is a Stage II epoch: the exactness check covers the Bernoulli actions too
    return TrainConfig(variant="M8", epochs=2, iters_per_epoch=3, lr=1e-3,
                       overrides=TINY_OVERRIDES + ["agents.warmup_epochs=1",
                                                   "agents.stage2_every=1"],
                       keep_epoch_checkpoints=False)


def test_checkpoint_round_trip_and_exact_resume(pairs, tmp_path):
    torch.set_num_threads(1)
    full = Trainer(_resume_cfg(), tmp_path / "full", progress=False, train_data=pairs)
    full.run()
    ref = [(r["step"], r["loss"]) for r in _records(tmp_path / "full")]
    assert len(ref) == 6

    part = Trainer(_resume_cfg(), tmp_path / "cut", progress=False, train_data=pairs)
    out = part.run(stop_after=4)                      # interrupted mid-epoch 1
    assert out["global_step"] == 4
    payload = torch.load(tmp_path / "cut" / "last.pt", weights_only=True)
    st = payload["metadata"]["train_state"]
    assert (st["epoch"], st["iteration"], st["global_step"]) == (1, 1, 4)
    ckpt = load_checkpoint(tmp_path / "cut" / "last.pt")
    for k, v in part.model.state_dict().items():
        assert torch.equal(ckpt.state_dict[k], v), k

    resumed = Trainer(_resume_cfg(), tmp_path / "cut", progress=False, train_data=pairs)
    resumed.run()
    got = [(r["step"], r["loss"]) for r in _records(tmp_path / "cut")]
    assert got == ref                                 # bit-identical losses, same steps
    for (k, a), b in zip(full.model.state_dict().items(), resumed.model.state_dict().values()):
        assert torch.equal(a, b), k

    with pytest.raises(ValueError, match="other settings"):
        Trainer(dataclasses.replace(_resume_cfg(), lr=5e-4), tmp_path / "cut", progress=False,
                train_data=pairs).run()


def test_init_starts_from_another_runs_weights(pairs, tmp_path):
    """--init: the weights of a finished run, a fresh optimiser and epoch 0."""
    torch.set_num_threads(1)
    first = Trainer(_resume_cfg(), tmp_path / "first", progress=False, train_data=pairs)
    first.run()
    tcfg = dataclasses.replace(_resume_cfg(), init=str(tmp_path / "first" / "last.pt"))
    tuned = Trainer(tcfg, tmp_path / "tuned", progress=False, train_data=pairs)
    for (k, a), b in zip(first.model.state_dict().items(), tuned.model.state_dict().values()):
        assert torch.equal(a, b), k
    fresh = Trainer(_resume_cfg(), tmp_path / "fresh", progress=False, train_data=pairs)
    assert not all(torch.equal(a, b) for a, b in zip(first.model.state_dict().values(),
                                                      fresh.model.state_dict().values()))
    tuned.run(stop_after=1)
    assert [r["step"] for r in _records(tmp_path / "tuned")] == [1]
    assert tuned.optimizer.param_groups[0]["lr"] == pytest.approx(tcfg.lr)
    with pytest.raises(ValueError, match="different config"):   # another architecture
        Trainer(dataclasses.replace(tcfg, variant="M1"), tmp_path / "m1", progress=False,
                train_data=pairs)


def test_tri_stage_schedule_drives_the_epochs(pairs, tmp_path):
    torch.set_num_threads(1)
    tcfg = TrainConfig(variant="M8", epochs=5, iters_per_epoch=1,
                       overrides=TINY_OVERRIDES + ["agents.warmup_epochs=2",
                                                   "agents.stage2_every=2"],
                       keep_epoch_checkpoints=False)
    tr = Trainer(tcfg, tmp_path / "m8", progress=False, train_data=pairs)
    tr.run()
    recs = _records(tmp_path / "m8")
    assert [r["stage"] for r in recs] == [1, 1, 2, 1, 2]
    assert [("full" in r) for r in recs] == [False, False, True, False, True]
    assert all(np.isfinite(r["full"]) for r in recs if "full" in r)
    assert tr.model.agents.stage == 2                 # set before the last epoch
    # alpha grows with the epoch, tau stays at its initial value before the first decay
    assert recs[0]["alpha"] == 0.0 and recs[4]["alpha"] > recs[2]["alpha"] > 0
    # the baseline has no agents: never a Stage II term
    tcfg1 = TrainConfig(variant="M1", epochs=3, iters_per_epoch=1,
                        overrides=TINY_OVERRIDES + ["agents.warmup_epochs=1"],
                        keep_epoch_checkpoints=False)
    Trainer(tcfg1, tmp_path / "m1", progress=False, train_data=pairs).run()
    assert not any("full" in r for r in _records(tmp_path / "m1"))


def test_augmentation_keeps_ground_truth_consistent():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(5000, 3)).astype(np.float32) + np.array([0, 0, 3], np.float32)
    T = np.eye(4)
    T[:3, 3] = [0.1, -0.2, 0.3]
    cfg = AugmentConfig(jitter=0.0, max_points=1000)
    out, T2, _ = augment_pair(pts, T, rng, cfg)
    assert out.shape == (1000, 3)
    # the same physical points land at the same camera coordinates
    cam_new = transform_points(T2, out.astype(np.float64))
    tree_ref = transform_points(T, pts.astype(np.float64))
    d = np.min(np.linalg.norm(cam_new[:50, None] - tree_ref[None], axis=2), axis=1)
    assert d.max() < 1e-4
    assert not np.allclose(T2, T)


def test_overrides_and_errors():
    cfg = apply_overrides(make_config("live", "M8"),
                          ["image_size=96,128", "interaction.image_levels=12x16,6x8",
                           "phase.enabled=false"])
    assert cfg.image_size == (96, 128) and cfg.interaction.image_levels == ((12, 16), (6, 8))
    assert cfg.phase.enabled is False
    with pytest.raises(ValueError, match="unknown config key"):
        apply_overrides(make_config(), ["point.nope=3"])
    with pytest.raises(ValueError, match="key=value"):
        apply_overrides(make_config(), ["image_size"])


def test_export_strips_training_state(pairs, tmp_path, capsys):
    torch.set_num_threads(1)
    tcfg = TrainConfig(variant="M8", epochs=1, iters_per_epoch=1, overrides=TINY_OVERRIDES,
                       keep_epoch_checkpoints=False)
    tr = Trainer(tcfg, tmp_path / "run", progress=False, train_data=pairs)
    tr.run()
    dst = tmp_path / "shipped.pt"
    assert train_main(["--export", str(tmp_path / "run" / "last.pt"), "--out", str(dst)]) == 0
    payload = torch.load(dst, weights_only=True)
    assert "train_state" not in payload["metadata"]
    assert payload["metadata"]["dtype"] == "float16"
    assert payload["metadata"]["training"]["train_config"]["variant"] == "M8"
    ckpt = load_checkpoint(dst)
    for k, v in tr.model.state_dict().items():
        if v.is_floating_point():
            assert torch.allclose(ckpt.state_dict[k], v, atol=1e-2, rtol=1e-2), k


def test_export_sets_deployed_inference_defaults_only(tmp_path, capsys):
    cfg = apply_overrides(make_config("live", "M8"), TINY_OVERRIDES)
    src = save_checkpoint(tmp_path / "src.pt", A2SI(cfg), cfg)
    dst = tmp_path / "deploy.pt"
    assert train_main(["--export", str(src), "--out", str(dst),
                       "--set", "matching.fine_topk=5", "--set", "pnp.iterations=123"]) == 0
    ckpt = load_checkpoint(dst)
    assert ckpt.config.matching.fine_topk == 5 and ckpt.config.pnp.iterations == 123
    assert ckpt.config.point.max_points == cfg.point.max_points
    assert ckpt.metadata["inference_overrides"] == ["matching.fine_topk=5", "pnp.iterations=123"]
    capsys.readouterr()
    assert train_main(["--export", str(src), "--out", str(tmp_path / "bad.pt"),
                       "--set", "point.max_points=10"]) != 0
    assert "point.max_points=10" in capsys.readouterr().err
    assert not (tmp_path / "bad.pt").exists()
