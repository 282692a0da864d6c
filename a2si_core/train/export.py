"""``a2si-train --export``: a training checkpoint -> a deployable one."""
from __future__ import annotations

from pathlib import Path

from a2si_core.checkpoint import load_checkpoint, save_checkpoint
from a2si_core.config import apply_inference_overrides
from a2si_core.model.a2si import A2SI


def export_checkpoint(src: str | Path, dst: str | Path, half: bool = True,
                      metadata: dict | None = None, overrides: list[str] = ()) -> Path:
    """A training checkpoint -> a deployable one (weights + config + data/metrics metadata);
    ``overrides`` may change its matching and PnP settings (the deployed defaults)."""
    ckpt = load_checkpoint(src)
    cfg = apply_inference_overrides(ckpt.config, list(overrides))
    model = A2SI(ckpt.config)
    model.load_state_dict(ckpt.state_dict)
    meta = {k: v for k, v in ckpt.metadata.items()
            if k not in ("train_state", "version", "created", "dtype")}
    st = ckpt.metadata.get("train_state") or {}
    if st:
        meta["training"] = {"train_config": st.get("train_config"), "best": st.get("best"),
                            "train_seconds": st.get("train_seconds"),
                            "world_size": st.get("world_size")}
    meta["source"] = str(src)
    if overrides:
        meta["inference_overrides"] = list(overrides)
    meta.update(metadata or {})
    return save_checkpoint(dst, model, cfg, meta, half=half)
