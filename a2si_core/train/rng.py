"""Training randomness: per-step seeds from (seed, epoch, iteration, rank) alone, and the global
RNG states captured into / restored from a checkpoint, which is what makes resume bit-exact."""
from __future__ import annotations

import random

import numpy as np
import torch


def step_seed(seed: int, epoch: int, iteration: int, rank: int) -> int:
    """The seed of one training step's generators, from (seed, epoch, iteration, rank) alone,
    so a resumed run draws what the uninterrupted one would."""
    return int(np.random.SeedSequence([seed, epoch, iteration, rank]).generate_state(1)[0])


def capture_rng() -> dict:
    """Global RNG states as plain containers (weights_only-loadable)."""
    np_state = np.random.get_state()
    state = {"torch": torch.get_rng_state(), "python": random.getstate(),
             "numpy": {"name": np_state[0], "keys": torch.from_numpy(np_state[1].astype(np.int64)),
                       "pos": int(np_state[2]), "has_gauss": int(np_state[3]),
                       "cached": float(np_state[4])}}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict) -> None:
    """Set the global RNGs back to a ``capture_rng`` state."""
    torch.set_rng_state(state["torch"])
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"],
                         n["has_gauss"], n["cached"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
