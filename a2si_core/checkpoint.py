"""A2SI checkpoint format: config + weights + metadata in one ``torch.save`` file.

Layout (plain containers only, so ``torch.load(..., weights_only=True)`` reads it)::

    {"format": "a2si-checkpoint", "format_version": 1,
     "config": ModelConfig.to_dict(),
     "state_dict": {name: tensor},             # float16 when saved with half=True
     "metadata": {"version": a2si_core version, "created": ISO time UTC, "dtype": "float32"|
                  "float16", ... caller's keys: "data", "metrics", "epoch", ...}}

Writes are atomic: a temporary file in the target folder, then ``os.replace``; a crash mid-save
never leaves a truncated checkpoint under the final name. When a config is requested at load,
every difference in a weight-shaping section fails with the list of differences; ``matching``
and ``pnp`` are inference-time settings and may differ (the requested values are used).
"""
from __future__ import annotations

import datetime
import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

import a2si_core
from a2si_core.config import INFERENCE_SECTIONS, ModelConfig

log = logging.getLogger(__name__)

FORMAT = "a2si-checkpoint"
FORMAT_VERSION = 1


@dataclass
class Checkpoint:
    config: ModelConfig
    state_dict: dict[str, torch.Tensor]
    metadata: dict[str, Any]


def save_checkpoint(path: str | os.PathLike, model: torch.nn.Module, cfg: ModelConfig,
                    metadata: dict[str, Any] | None = None, half: bool = False) -> Path:
    """Write ``model``'s weights with ``cfg`` and ``metadata`` to ``path`` atomically.

    Args:
        path: destination file (its folder is created).
        model: the A2SI module (its ``state_dict`` is stored on CPU).
        cfg: the config the model was built from.
        metadata: extra JSON-like entries (data set, metrics, epoch, ...).
        half: store floating tensors as float16 (half the size; loaded back as float32).

    Returns:
        the path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {}
    for name, tensor in model.state_dict().items():
        tensor = tensor.detach().cpu()
        state[name] = tensor.half() if half and tensor.is_floating_point() else tensor.clone()
    meta = {"version": a2si_core.__version__,
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "dtype": "float16" if half else "float32"}
    meta.update(metadata or {})
    payload = {"format": FORMAT, "format_version": FORMAT_VERSION, "config": cfg.to_dict(),
               "state_dict": state, "metadata": meta}
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp makes the file private (0600); a checkpoint is meant to be shared like any
        # file the user writes, so give it the mode open() would have.
        os.chmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def load_checkpoint(path: str | os.PathLike, cfg: ModelConfig | None = None,
                    map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read a checkpoint (``weights_only=True``) and check it against ``cfg`` if given.

    Returns:
        Checkpoint whose ``config`` is the stored one, with ``cfg``'s matching/pnp sections
        when ``cfg`` is given; float16 weights are returned as float32.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not an A2SI checkpoint, or ``cfg`` differs in a weight-shaping section
            (the message lists every difference).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means "not ours"
        raise ValueError(f"{path} is not a readable A2SI checkpoint: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path} is not an A2SI checkpoint (no '{FORMAT}' format tag)")
    if payload.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: checkpoint format version {payload.get('format_version')} "
                         f"is not supported (expected {FORMAT_VERSION})")
    stored = ModelConfig.from_dict(payload["config"])
    if cfg is not None:
        diffs = stored.diff(cfg)
        blocking = [d for d in diffs if not d.startswith(INFERENCE_SECTIONS)]
        if blocking:
            raise ValueError(f"checkpoint {path} was trained with a different config "
                             f"(checkpoint != requested): " + "; ".join(blocking))
        if diffs:
            log.info("using requested inference settings over the checkpoint's: %s",
                     "; ".join(diffs))
            stored = ModelConfig.from_dict({**payload["config"], "matching": cfg.to_dict()["matching"],
                                            "pnp": cfg.to_dict()["pnp"]})
    state = {k: v.float() if v.dtype == torch.float16 else v
             for k, v in payload["state_dict"].items()}
    return Checkpoint(config=stored, state_dict=state, metadata=dict(payload.get("metadata", {})))


def load_model(path: str | os.PathLike, cfg: ModelConfig | None = None,
               device: str | torch.device = "cpu"):
    """Build the A2SI model a checkpoint describes and load its weights (eval mode).

    Returns:
        (model, Checkpoint).
    """
    from a2si_core.model.a2si import A2SI

    ckpt = load_checkpoint(path, cfg)
    model = A2SI(ckpt.config)
    result = model.load_state_dict(ckpt.state_dict, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise ValueError(f"checkpoint {path} does not fit its own config: missing "
                         f"{result.missing_keys[:5]}, unexpected {result.unexpected_keys[:5]}")
    return model.to(device).eval(), ckpt
