"""The image branch on ALIKED's pretrained encoder (preset live-aliked): shapes, freezing,
input convention, config errors, and a training smoke run with it."""
import dataclasses

import numpy as np
import pytest
import torch

from _train import TINY_OVERRIDES, synthetic_pairs
from a2si_core.checkpoint import load_checkpoint
from a2si_core.config import apply_overrides, make_config
from a2si_core.model.a2si import A2SI, prepare_image
from a2si_core.model.pretrained_backbone import PretrainedImageBackbone
from a2si_core.train.train import TrainConfig, Trainer

needs_wheel = pytest.mark.usefixtures("weights_installed")     # tests/conftest.py


def test_maps_have_the_resnet_branchs_shapes():
    cfg = make_config("live-aliked", "M8")
    backbone = PretrainedImageBackbone(cfg.image).eval()
    with torch.inference_mode():
        img_feats_c, img_feats_f = backbone(torch.rand(1, 3, 240, 320))
    assert img_feats_c.shape == (1, cfg.image.coarse_channels, 30, 40)
    assert img_feats_f.shape == (1, cfg.image.fine_channels, 120, 160)


def test_frozen_encoder_gets_no_gradient_and_keeps_its_statistics():
    cfg = make_config("live-aliked", "M8")
    backbone = PretrainedImageBackbone(cfg.image)
    backbone.train()
    assert not backbone.encoder.training and backbone.coarse_mix.training
    bn = next(m for m in backbone.encoder.modules() if isinstance(m, torch.nn.BatchNorm2d))
    before = bn.running_mean.clone()
    img_feats_c, img_feats_f = backbone(torch.rand(1, 3, 64, 96))
    (img_feats_c.square().mean() + img_feats_f.square().mean()).backward()
    assert all(p.grad is None for p in backbone.encoder.parameters())
    assert backbone.coarse_mix[0].weight.grad is not None
    assert torch.equal(bn.running_mean, before)

    trainable = dataclasses.replace(cfg.image, encoder_trainable=True)
    tuned = PretrainedImageBackbone(trainable).train()
    assert tuned.encoder.training
    img_feats_c, _ = tuned(torch.rand(1, 3, 64, 96))
    img_feats_c.mean().backward()
    assert any(p.grad is not None for p in tuned.encoder.parameters())


def test_input_is_not_mean_subtracted_for_the_pretrained_encoder():
    image = np.full((48, 64, 3), 200, np.uint8)
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    cfg = apply_overrides(make_config("live-aliked", "M8"), ["image_size=48,64"])
    img, _, _ = prepare_image(image, K, cfg)
    assert img.shape == (1, 3, 48, 64) and torch.allclose(img, torch.full_like(img, 200 / 255))
    resnet_img, _, _ = prepare_image(image, K, apply_overrides(make_config("live", "M8"),
                                                               ["image_size=48,64"]))
    assert torch.allclose(resnet_img, torch.zeros_like(resnet_img), atol=1e-6)


def test_bad_settings_are_named():
    image_cfg = make_config("live-aliked", "M8").image
    with pytest.raises(ValueError, match="in_channels must be 3"):
        PretrainedImageBackbone(dataclasses.replace(image_cfg, in_channels=1))
    with pytest.raises(ValueError, match="fine_stride must be 2"):
        PretrainedImageBackbone(dataclasses.replace(image_cfg, fine_stride=1))


@needs_wheel
def test_training_from_scratch_starts_from_the_published_weights(tmp_path):
    from a2si_core.model.aliked import load_pretrained

    torch.set_num_threads(1)
    tcfg = TrainConfig(preset="live-aliked", variant="M8", overrides=TINY_OVERRIDES, epochs=1,
                       iters_per_epoch=2, keep_epoch_checkpoints=False)
    trainer = Trainer(tcfg, tmp_path / "run", progress=False, train_data=synthetic_pairs(2))
    published = load_pretrained("aliked-t16").state_dict()
    start = {k: v.clone() for k, v in trainer.model.image_backbone.encoder.state_dict().items()}
    assert all(torch.equal(start[k], v) for k, v in published.items())
    head = trainer.model.image_backbone.coarse_mix[0].weight.detach().clone()
    out = trainer.run()
    assert np.isfinite(out["last_loss"])
    after = trainer.model.image_backbone.encoder.state_dict()
    assert all(torch.equal(after[k], v) for k, v in start.items())     # frozen: untouched
    assert not torch.equal(trainer.model.image_backbone.coarse_mix[0].weight, head)


def test_a_checkpoint_of_it_builds_without_the_wheel(tmp_path):
    # A2SI(cfg) never reads the wheel: a saved model carries its encoder weights.
    cfg = make_config("live-aliked", "M8")
    model = A2SI(cfg)
    again = A2SI(cfg)
    again.load_state_dict(model.state_dict())
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(),
                                                 again.state_dict().values()))


@needs_wheel
def test_init_skip_keeps_a_trained_model_but_its_image_branch(tmp_path):
    """--init-skip: a ResNet model's weights start an ALIKED one everywhere but the skipped
    modules, which start as from scratch (the encoder from its published weights)."""
    from a2si_core.model.aliked import load_pretrained

    torch.set_num_threads(1)
    pairs = synthetic_pairs(2)
    resnet = TrainConfig(variant="M8", overrides=TINY_OVERRIDES, epochs=1, iters_per_epoch=1,
                         keep_epoch_checkpoints=False)
    Trainer(resnet, tmp_path / "resnet", progress=False, train_data=pairs).run()
    ckpt = str(tmp_path / "resnet" / "last.pt")
    stored = load_checkpoint(ckpt).state_dict
    tcfg = TrainConfig(preset="live-aliked", variant="M8", overrides=TINY_OVERRIDES, epochs=1,
                       iters_per_epoch=1, keep_epoch_checkpoints=False, init=ckpt,
                       init_skip=["image_backbone", "phase"])
    model = Trainer(tcfg, tmp_path / "g", progress=False, train_data=pairs).model
    own = model.state_dict()
    skipped = [k for k in own if k.startswith(("image_backbone.", "phase."))]
    kept = [k for k in own if k not in skipped]
    assert kept and skipped
    assert all(torch.equal(own[k], stored[k]) for k in kept)
    published = load_pretrained("aliked-t16").state_dict()
    assert all(torch.equal(model.image_backbone.encoder.state_dict()[k], v)
               for k, v in published.items())

    with pytest.raises(ValueError, match="different config"):        # no skip: refused
        Trainer(dataclasses.replace(tcfg, init_skip=[]), tmp_path / "a", progress=False,
                train_data=pairs)
    with pytest.raises(ValueError, match=r"do not match.*phase\.adaptor"):  # phase's input differs
        Trainer(dataclasses.replace(tcfg, init_skip=["image_backbone"]), tmp_path / "b",
                progress=False, train_data=pairs)
    with pytest.raises(ValueError, match="no module"):
        Trainer(dataclasses.replace(tcfg, init_skip=["image_backbone", "phase", "nonesuch"]),
                tmp_path / "c", progress=False, train_data=pairs)
    with pytest.raises(ValueError, match="needs --init"):
        Trainer(dataclasses.replace(tcfg, init=None), tmp_path / "d", progress=False,
                train_data=pairs)
