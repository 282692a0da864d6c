"""The training configuration: ``TrainConfig`` (with ``AugmentConfig``), what may change on a
resume, the mix and loss settings derived from it, and ``a2si-train``'s flags generated from
its fields (``add_config_flags``, ``config_from_args``)."""
from __future__ import annotations

import argparse
import dataclasses
import math
import typing
from dataclasses import dataclass, field

from a2si_core.config import (PRESETS, ModelConfig, apply_overrides, make_config, parse_value,
                              split_key_value)
from a2si_core.train.losses import LossConfig


@dataclass
class AugmentConfig:
    """Geometric augmentation of a training pair (``augment_pair``): the cloud is moved and
    thinned, the ground truth follows."""
    enabled: bool = True
    max_rotation_deg: float = 10.4            # about a random axis through the cloud centre
    translation_std: float = 0.1 / math.sqrt(3.0)  # metres per axis
    jitter: float = 0.0025                    # metres, uniform +-
    max_points: int = 30000                   # random thinning of the input cloud


@dataclass
class TrainConfig:
    """Everything a training run depends on (stored in its checkpoints; a resume must match it
    except for ``RESUMABLE_CHANGES``); ``a2si-train``'s flags are generated from its fields."""
    preset: str = "live"
    variant: str = "M8"
    overrides: list[str] = field(default_factory=list)   # "section.key=value" on the preset
    epochs: int = 20
    iters_per_epoch: int = 0                  # 0 = one pass over the training pairs
    lr: float = 1e-4
    weight_decay: float = 1e-6
    lr_decay: float = 0.95                    # multiplied into lr after every epoch
    grad_clip: float = 0.0                    # max grad norm, 0 = off (the baseline: off)
    seed: int = 0
    checkpoint_every: int = 0                 # also save last.pt every N iterations (0 = epochs only)
    keep_epoch_checkpoints: bool = True       # epoch_NNN.pt next to last.pt
    supervision_pixel_stride: int = 2         # pixels (network input) used for patch overlaps
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: list[str] = field(default_factory=list)         # "dataset:root" or manifest paths
    split: str = "all"
    frames: str | None = None                 # "START:END" for the real data (END exclusive)
    image_stride: int = 25
    val_data: list[str] = field(default_factory=list)
    val_split: str = "all"
    val_frames: str | None = None
    val_image_stride: int = 25
    val_every: int = 0                        # epochs between validations (0 = never)
    val_max_pairs: int = 0                    # 0 = all validation pairs
    init: str | None = None                   # checkpoint whose weights start the run (fine-tune)
    init_skip: list[str] = field(default_factory=list)   # module prefixes of init NOT loaded
    novel_views: float = 0.0                  # share of samples whose image is a novel view
    map_crops: float = 0.0                    # share of samples whose cloud is a training-map crop
    photometric: bool = False                 # photometric augmentation of the training images

    def to_dict(self) -> dict:
        """Plain nested dict (the checkpoint's ``train_config``)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        """The inverse of ``to_dict``; unknown keys are a ValueError naming them."""
        d = dict(d)
        aug = AugmentConfig(**d.pop("augment", {}))
        loss = LossConfig(**d.pop("loss", {}))
        known = {f.name for f in dataclasses.fields(cls)}
        extra = set(d) - known
        if extra:
            raise ValueError(f"unknown training config key(s): {sorted(extra)}")
        return cls(augment=aug, loss=loss, **d)

    def model_config(self) -> ModelConfig:
        """The model config: the preset and variant with ``overrides`` applied."""
        return apply_overrides(make_config(self.preset, self.variant), self.overrides)


# Fields that may change between the runs of one run folder without breaking its resume.
RESUMABLE_CHANGES = {"epochs", "checkpoint_every", "val_every", "val_max_pairs",
                      "keep_epoch_checkpoints"}


def mix_config(tcfg: TrainConfig):
    """The MixConfig of --novel-views / --map-crops / --photometric, or None when all are off
    (the pairs are then used as they are)."""
    from a2si_core.data.photometric import PhotometricConfig
    from a2si_core.data.training_mix import MixConfig

    if not (tcfg.novel_views or tcfg.map_crops or tcfg.photometric):
        return None
    return MixConfig(novel_views=tcfg.novel_views, map_crops=tcfg.map_crops,
                     photometric=PhotometricConfig() if tcfg.photometric else None)


def loss_config(overrides: list[str]) -> LossConfig:
    """The default LossConfig with ``KEY=VALUE`` overrides; unknown keys and values that do not
    parse as the field's type are a ValueError naming them."""
    values = dataclasses.asdict(LossConfig())
    for item in overrides:
        key, text = split_key_value(item, "--loss")
        if key not in values:
            raise ValueError(f"--loss '{item}': unknown loss setting '{key}', expected one of "
                             f"{', '.join(sorted(values))}")
        try:
            values[key] = parse_value(text, values[key])
        except ValueError:
            raise ValueError(f"--loss '{item}': expected {type(values[key]).__name__}, "
                             f"got '{text}'") from None
    return LossConfig(**values)


# a2si-train's flags for the TrainConfig fields, in --help order. Each flag takes its type and
# default from the field and its name from the field's (dashes for underscores) unless "flag"
# says otherwise; the rest are argparse's keywords. A bool field defaulting to True is a --no-...
# flag; a list field is repeatable; "augment.max_points" is a field of TrainConfig.augment;
# "loss" collects LossConfig KEY=VALUE settings (``loss_config``). Fields with no entry here
# (augment's rotation, translation and jitter) have no flag.
_SPLITS = ["train", "val", "test", "all"]
_FIELD_FLAGS: dict[str, dict] = {
    "preset": dict(choices=sorted(PRESETS)),
    "variant": dict(choices=[f"M{i}" for i in range(1, 9)]),
    "overrides": dict(flag="--set", metavar="KEY=VALUE",
                      help="model config override, e.g. point.max_points=4000 (repeatable); with "
                           "--export: matching.* and pnp.* only, the deployed defaults"),
    "loss": dict(metavar="KEY=VALUE", help="loss setting (a LossConfig field), e.g. "
                 "fine_neg_radius_3d=0.05 (repeatable)"),
    "data": dict(metavar="SPEC",
                 help="7scenes:ROOT, rgbdv2:ROOT, synthetic:DIR or a manifest (repeatable)"),
    "split": dict(choices=_SPLITS),
    "frames": dict(metavar="START:END[,...]",
                   help="frame range(s) of the data, END exclusive (e.g. 0:450; 0:275,475:600 "
                        "for the far-view split)"),
    "image_stride": {},
    "val_data": dict(metavar="SPEC"),
    "val_split": dict(choices=_SPLITS),
    "val_frames": dict(metavar="START:END"),
    "val_image_stride": {},
    "val_every": dict(help="epochs (0 = never)"),
    "val_max_pairs": {},
    "epochs": {},
    "iters_per_epoch": dict(help="iterations per epoch and process (0 = one pass over the pairs)"),
    "lr": {},
    "weight_decay": {},
    "lr_decay": dict(help="per epoch"),
    "grad_clip": {},
    "seed": {},
    "checkpoint_every": dict(help="also save last.pt every N iterations"),
    "keep_epoch_checkpoints": dict(flag="--no-epoch-checkpoints"),
    "augment.enabled": dict(flag="--no-augment"),
    "augment.max_points": dict(flag="--max-points", help="random thinning of the training clouds"),
    "novel_views": dict(metavar="FRACTION",
                        help="share of training samples whose image is rendered from the fused "
                             "training map at a pose near the recorded one (0 = off)"),
    "map_crops": dict(metavar="FRACTION",
                      help="share of training samples whose cloud is a frustum crop of the fused "
                           "training map, the node's map-mode input (0 = off)"),
    "photometric": dict(help="photometric augmentation of the training images (brightness, "
                             "contrast, gamma, colour, blur, noise)"),
    "supervision_pixel_stride": dict(flag="--supervision-stride",
                                     help="pixel stride of the GT patch overlaps (network input "
                                          "pixels)"),
    "init": dict(metavar="CKPT",
                 help="start from CKPT's weights (same preset/variant architecture), e.g. to "
                      "fine-tune on corrected data; optimiser and schedule start afresh"),
    "init_skip": dict(metavar="PREFIX",
                      help="with --init: a module prefix (e.g. image_backbone, phase) whose "
                           "weights are not taken from CKPT but start as in a run from scratch "
                           "(the image encoder from its published weights); every other weight "
                           "must match CKPT's in name and shape. Lets a run change one branch "
                           "(e.g. --preset live-aliked) and keep the rest of a trained model"),
}


def _field_type_and_default(path: str):
    """The type hint and default value of the TrainConfig field ``path`` ("a" or "a.b")."""
    owner = TrainConfig()
    *sections, name = path.split(".")
    for section in sections:
        owner = getattr(owner, section)
    return typing.get_type_hints(type(owner))[name], getattr(owner, name)


def _add_field_flag(ap: argparse.ArgumentParser, path: str, options: dict) -> None:
    """One flag of ``_FIELD_FLAGS``; its value lands in ``args.<path with _ for .>``."""
    kw = dict(options)
    flag = kw.pop("flag", "--" + path.rsplit(".", 1)[-1].replace("_", "-"))
    kw["dest"] = path.replace(".", "_")
    hint, default = _field_type_and_default(path)
    if hint is bool:
        kw["action"] = "store_false" if default else "store_true"
    else:
        if "choices" not in kw:   # the metavar argparse derives from the flag, not ``dest``
            kw.setdefault("metavar", flag.lstrip("-").replace("-", "_").upper())
        if path == "loss" or typing.get_origin(hint) is list:
            kw.update(action="append", default=[])
        else:
            scalar = next((a for a in typing.get_args(hint) if a is not type(None)), hint)
            kw.update(type=scalar, default=default)
    ap.add_argument(flag, **kw)


def add_config_flags(ap: argparse.ArgumentParser) -> None:
    """One flag per ``_FIELD_FLAGS`` entry, in its order."""
    for path, options in _FIELD_FLAGS.items():
        _add_field_flag(ap, path, options)


def config_from_args(args) -> TrainConfig:
    """The TrainConfig of ``build_parser`` arguments: each ``_FIELD_FLAGS`` flag into its field
    (``augment.*`` into an AugmentConfig, ``loss`` through ``loss_config``)."""
    values = {path: getattr(args, path.replace(".", "_")) for path in _FIELD_FLAGS}
    values = {k: list(v) if isinstance(v, list) else v for k, v in values.items()}
    augment = {k.split(".", 1)[1]: values.pop(k) for k in list(values) if k.startswith("augment.")}
    values["loss"] = loss_config(values["loss"])
    return TrainConfig(augment=AugmentConfig(**augment), **values)
