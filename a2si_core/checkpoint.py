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

A checkpoint is untrusted input: every way it can be wrong is a ``ValueError`` naming the
problem, found before anything is built from it. ``load_checkpoint`` checks the layout (a
config dict that ``ModelConfig`` accepts, a state dict of named tensors, finite floating
weights); ``load_model`` first builds the config's model with meta tensors (no memory),
so missing or unexpected weights, wrong shapes and a config that asks for far more memory
than its weights hold are refused before a real allocation. A pickle that is not plain data is
refused by name, and torch's advice to retry with ``weights_only=False`` is never passed on:
that would run code from the file.
"""
from __future__ import annotations

import datetime
import logging
import os
import pickle
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch.overrides import TorchFunctionMode

import a2si_core
from a2si_core.config import INFERENCE_SECTIONS, ModelConfig

log = logging.getLogger(__name__)

FORMAT = "a2si-checkpoint"
FORMAT_VERSION = 1


@dataclass
class Checkpoint:
    """A loaded checkpoint (what ``load_checkpoint`` returns): the stored model config, the
    weights by parameter name, and the metadata dict (version, created, dtype, caller's keys)."""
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
    """Read a checkpoint (``weights_only=True``), validate it, and check it against ``cfg``.

    Returns:
        Checkpoint whose ``config`` is the stored one, with ``cfg``'s matching/pnp sections
        when ``cfg`` is given; float16 weights are returned as float32.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a readable A2SI checkpoint, a malformed one (missing or mistyped
            entries, a config ``ModelConfig`` refuses, non-tensor or non-finite weights), or
            ``cfg`` differs in a weight-shaping section (the message lists every difference).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means "not ours"
        # from None: torch's own exception, with its weights_only=False advice, is not chained
        raise ValueError(f"{path} is not a readable A2SI checkpoint: {_load_failure(exc)}"
                         ) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path} is not an A2SI checkpoint (no '{FORMAT}' format tag)")
    if payload.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: checkpoint format version {payload.get('format_version')} "
                         f"is not supported (expected {FORMAT_VERSION})")
    for key in ("config", "state_dict"):
        if key not in payload:
            raise ValueError(f"{path}: malformed checkpoint, it has no '{key}' entry")
    metadata = payload.get("metadata", {})
    for key, value in (("config", payload["config"]), ("state_dict", payload["state_dict"]),
                       ("metadata", metadata)):
        if not isinstance(value, dict):
            raise ValueError(f"{path}: malformed checkpoint, its '{key}' is a "
                             f"{type(value).__name__}, not a dict")
    stored = _config(payload["config"], path)
    state = _state_dict(payload["state_dict"], path)
    if cfg is not None:
        diffs = stored.diff(cfg)
        blocking = [d for d in diffs if not d.startswith(INFERENCE_SECTIONS)]
        if blocking:
            raise ValueError(f"checkpoint {path} was trained with a different config "
                             f"(checkpoint != requested): " + "; ".join(blocking))
        if diffs:
            log.info("using requested inference settings over the checkpoint's: %s",
                     "; ".join(diffs))
            stored = _config({**payload["config"], "matching": cfg.to_dict()["matching"],
                              "pnp": cfg.to_dict()["pnp"]}, path)
    return Checkpoint(config=stored, state_dict=state, metadata=dict(metadata))


_PICKLED_GLOBAL = re.compile(r"GLOBAL ([\w.]+)")
_UNPICKLER_REASON = re.compile(r"WeightsUnpickler error:\s*([^\n]+)")


def _load_failure(exc: Exception) -> str:
    """Why torch.load failed, in words that never suggest loading the file unsafely."""
    text = str(exc)
    if isinstance(exc, pickle.UnpicklingError):
        named = _PICKLED_GLOBAL.search(text)
        if named:
            return (f"it holds a pickled '{named.group(1)}', which is neither a tensor nor a "
                    "plain container (an A2SI checkpoint holds nothing else); refused unread")
        reason = _UNPICKLER_REASON.search(text)
        detail = f" ({reason.group(1).strip()})" if reason else ""
        return f"its pickle is not plain tensors and containers{detail}"
    first = text.strip().splitlines()[0] if text.strip() else type(exc).__name__
    # torch words its advice differently across versions: never let any of it through
    return first if "weights_only" not in first else type(exc).__name__


def _config(data: dict, path: Path) -> ModelConfig:
    try:
        return ModelConfig.from_dict(data)
    except (TypeError, ValueError, AttributeError, KeyError) as exc:
        raise ValueError(f"{path}: malformed checkpoint config: {exc}") from None


def _state_dict(state: dict, path: Path) -> dict[str, torch.Tensor]:
    """Named tensors, all floating ones finite, float16 returned as float32."""
    wrong = [repr(k) for k, v in state.items() if not isinstance(k, str)
             or not isinstance(v, torch.Tensor) or v.layout != torch.strided]
    if wrong:
        raise ValueError(f"{path}: malformed checkpoint, state_dict entries that are not named "
                         f"dense tensors: {', '.join(wrong[:5])}{' ...' if len(wrong) > 5 else ''}")
    bad = [k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise ValueError(f"{path}: checkpoint weights are not finite (NaN/Inf) in {len(bad)} "
                         f"tensor(s): {', '.join(bad[:5])}{' ...' if len(bad) > 5 else ''}")
    return {k: v.float() if v.dtype == torch.float16 else v for k, v in state.items()}


class _MetaFactories(TorchFunctionMode):
    """The sized tensor factories return uninitialised ``meta`` tensors: building a model from
    an untrusted config under this mode allocates no memory, whatever sizes it asks for.

    Not ``with torch.device("meta")``: that sends ``arange`` and the random factories through
    torch's Python reference kernels, whose first use imports sympy and some 800 modules
    (~60 MB kept by every process that loads a checkpoint). Values do not matter here, so every
    sized factory becomes a native ``torch.empty(..., device="meta")``; other tensors (small
    buffers from ``arange`` / ``torch.tensor``) stay real.
    """
    _SIZED = (torch.empty, torch.zeros, torch.ones, torch.rand, torch.randn)

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in self._SIZED or func is torch.full:
            if "size" in kwargs:
                size = kwargs["size"]
            elif func is torch.full or (len(args) == 1 and not isinstance(args[0], int)):
                size = args[0]                      # f(size, ...) or f((n, m))
            else:
                size = args                         # f(n, m)
            return torch.empty(tuple(size), dtype=kwargs.get("dtype"), device="meta")
        return func(*args, **kwargs)


# A built model may hold a little more than its weights (non-persistent buffers such as kernel
# points and Fourier bands: kilobytes); a config asking for more than this beyond them is not
# the checkpoint's own.
_SLACK_BYTES = 64 * 2 ** 20


def load_model(path: str | os.PathLike, cfg: ModelConfig | None = None,
               device: str | torch.device = "cpu"):
    """Build the A2SI model a checkpoint describes and load its weights (eval mode).

    The config's model is first built with meta tensors and compared with the weights, so a
    checkpoint whose config does not fit its weights costs no allocation.

    Returns:
        (model, Checkpoint).

    Raises:
        FileNotFoundError, ValueError: as ``load_checkpoint``; ValueError also when the config
            does not build a model, or the weights do not fit it (names, shapes, memory).
    """
    from a2si_core.model.a2si import A2SI

    ckpt = load_checkpoint(path, cfg)
    try:
        with _MetaFactories():
            skeleton = A2SI(ckpt.config)
    except Exception as exc:  # noqa: BLE001 - the config is file content: any failure is its fault
        raise ValueError(f"checkpoint {path}: its config does not build a model: "
                         f"{type(exc).__name__}: {exc}") from None
    expected = skeleton.state_dict()
    missing = sorted(set(expected) - set(ckpt.state_dict))
    unexpected = sorted(set(ckpt.state_dict) - set(expected))
    if missing or unexpected:
        raise ValueError(f"checkpoint {path} does not fit its own config: missing "
                         f"{missing[:5]}, unexpected {unexpected[:5]}")
    shapes = [f"{k} {tuple(w.shape)} {w.dtype} != {tuple(v.shape)} {v.dtype}"
              for k, v in expected.items() if (w := ckpt.state_dict[k]).shape != v.shape
              or w.is_floating_point() != v.is_floating_point() or w.is_complex()]
    if shapes:
        raise ValueError(f"checkpoint {path}: {len(shapes)} weight(s) do not have the shape or "
                         f"kind its config gives (checkpoint != config): {'; '.join(shapes[:5])}")
    need = sum(t.numel() * t.element_size()
               for t in [*skeleton.parameters(), *skeleton.buffers()])
    have = sum(t.numel() * t.element_size() for t in ckpt.state_dict.values())
    if need > have + _SLACK_BYTES:
        raise ValueError(f"checkpoint {path}: its config asks for {need / 2 ** 30:.1f} GiB, its "
                         f"weights hold {have / 2 ** 30:.3f} GiB")
    del skeleton
    model = A2SI(ckpt.config)
    model.load_state_dict(ckpt.state_dict)
    return model.to(device).eval(), ckpt
