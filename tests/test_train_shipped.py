"""The shipped default checkpoint: safe loading, size, provenance, and a real validation pair."""
from pathlib import Path

import numpy as np
import pytest
import torch

from a2si_core.checkpoint import load_model
from a2si_core.data.fragments import fragment_windows, fuse_fragment
from a2si_core.data.readers import open_reader
from a2si_core.geometry import invert_transform
from a2si_core.metrics import registration_rmse
from a2si_core.registrar import DEFAULT_CHECKPOINT, Registrar

MAX_BYTES = 25 * 1024 * 1024
# A pair of the held-out redkitchen frames 450-599 (never trained on): image 500 against the
# fragment fused from frames 550-574. The shipped model registers 25 of the 30 validation pairs
# (MODEL_CARD.md); this one with RMSE 2.7 cm in that evaluation (the registered pairs' median
# is 3.4 cm, the threshold 10 cm, so a regression of the model shows here).
VAL_IMAGE, VAL_WINDOW = 500, 4


@pytest.fixture(scope="module")
def shipped() -> Path:
    if not DEFAULT_CHECKPOINT.is_file():
        pytest.skip(f"no shipped checkpoint at {DEFAULT_CHECKPOINT} yet (export one with "
                    "a2si-train --export, see docs/training.md)")
    return DEFAULT_CHECKPOINT


def test_shipped_checkpoint_loads_weights_only(shipped):
    assert shipped.stat().st_size <= MAX_BYTES
    payload = torch.load(shipped, map_location="cpu", weights_only=True)
    assert payload["format"] == "a2si-checkpoint"
    assert payload["config"]["preset"] == "live" and payload["config"]["variant"] == "M8"
    meta = payload["metadata"]
    assert "train_state" not in meta                      # no optimiser state shipped
    assert meta["data"]["frames"] == "0:450"              # the validation frames stayed out
    assert {"IR", "FMR", "RR"} <= set(meta["metrics"])


def test_shipped_checkpoint_registers_a_validation_pair(shipped, shared_data):
    torch.set_num_threads(2)
    reader = open_reader("7scenes", shared_data / "7scenes" / "redkitchen",
                         frames=range(450, 600))
    seq = next(iter(reader.sequences()))
    window = fragment_windows(seq.frames, 25)[VAL_WINDOW]
    fragment = fuse_fragment(window)
    image_frame = next(f for f in seq.frames if f.index == VAL_IMAGE)
    T_gt = invert_transform(image_frame.T_world_from_cam) @ fragment.T_world_from_fragment
    reg = Registrar.from_checkpoint()
    res = reg.register(image_frame.load_color(), image_frame.K, fragment.points)
    assert res.registered, res.reason
    rmse = registration_rmse(fragment.points, res.T_cam_from_cloud, T_gt)
    assert rmse < 0.10, f"RMSE {rmse:.3f} m on {seq.name} image {VAL_IMAGE}"
    assert np.isfinite(res.pixels).all() and res.num_inliers >= reg.cfg.pnp.min_inliers


COMPARISON = Path(__file__).resolve().parents[1] / "weights" / "comparison"


# (file, variant, what it was --init from, the steps of its own run: --init restarts the count).
# Only the baseline beside the shipped model is kept in the tree; the earlier comparison
# checkpoints' figures stay in docs/experiments.md.
COMPARED = [("m1-same-budget-as-shipped.pt", "M1", "scratch4-m1/epoch_060.pt", 6_100)]


@pytest.mark.parametrize("name,variant,init,steps", COMPARED)
def test_same_budget_comparison_checkpoints_load(name, variant, init, steps):
    """The model card's same-budget tables name these files: they must be the variant and
    run they claim, with the validation frames kept out of their training data."""
    model, ckpt = load_model(COMPARISON / name)
    assert ckpt.config.variant == variant and ckpt.config.preset == "live"
    assert ckpt.metadata["data"]["frames"] == "0:450"
    assert ckpt.metadata["global_step"] == steps
    got = ckpt.metadata["training"]["train_config"]["init"]
    assert (got is None) if init is None else got.endswith(init)
    assert 0.0 <= ckpt.metadata["metrics"]["RR"] <= 1.0
    assert sum(p.numel() for p in model.parameters()) > 1_000_000
