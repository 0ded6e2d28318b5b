"""Orbax checkpoints of a whole `TrainState` (networks, optimiser states, targets, temperature,
buffers, curriculum pool, RNG), with host metadata beside them.

Layout: `<run_dir>/checkpoints/<env_steps>/` (orbax) and `.../<env_steps>.json` (host metadata:
round index, config). A checkpoint is written to a temporary name and renamed by orbax, so an
interrupted save never replaces a good one; `latest` skips directories orbax did not finish.
"""

from __future__ import annotations

import json
import os
from typing import Any

import jax
import orbax.checkpoint as ocp

__all__ = ["CheckpointError", "latest", "latest_meta", "restore", "save"]


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read back into the expected state."""


def _root(run_dir: str) -> str:
    return os.path.join(os.path.abspath(run_dir), "checkpoints")


def save(run_dir: str, step: int, state: Any, meta: dict) -> str:
    """Write `state` at `step`; returns the checkpoint path."""
    root = _root(run_dir)
    os.makedirs(root, exist_ok=True)
    path = os.path.join(root, str(step))
    with ocp.StandardCheckpointer() as ckpt:
        ckpt.save(path, state, force=True)
    if jax.process_index() == 0:  # every process of a multi-process run holds the same meta
        with open(path + ".json", "w") as f:
            json.dump(meta, f, indent=1, default=str)
    return path


def latest(run_dir: str) -> int | None:
    """Largest completed checkpoint step under run_dir, or None."""
    root = _root(run_dir)
    if not os.path.isdir(root):
        return None
    steps = [int(d) for d in os.listdir(root)
             if d.isdigit() and os.path.isfile(os.path.join(root, d + ".json"))]
    return max(steps) if steps else None


def latest_meta(run_dir: str) -> dict | None:
    """Host metadata of the latest checkpoint under run_dir, or None."""
    step = latest(run_dir)
    if step is None:
        return None
    with open(os.path.join(_root(run_dir), f"{step}.json")) as f:
        return json.load(f)


def restore(run_dir: str, target: Any, step: int | None = None) -> tuple[Any, dict]:
    """Restore into the structure (and shardings) of `target`, e.g. a freshly initialised state.

    Raises CheckpointError naming the path when nothing is there, when the tree or shapes do
    not match `target`, or when the files are damaged.
    """
    step = latest(run_dir) if step is None else step
    if step is None:
        raise CheckpointError(f"no checkpoint under {_root(run_dir)!r}")
    path = os.path.join(_root(run_dir), str(step))
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target)
    try:
        with ocp.StandardCheckpointer() as ckpt:
            state = ckpt.restore(path, abstract)
        with open(path + ".json") as f:
            meta = json.load(f)
    except Exception as e:  # orbax raises many kinds; one clear error for the caller
        raise CheckpointError(f"checkpoint {path!r} cannot be restored: {e}") from e
    mismatched = [
        (jax.tree_util.keystr(k), a.shape, b.shape)
        for (k, a), b in zip(jax.tree_util.tree_leaves_with_path(state),
                             jax.tree.leaves(target), strict=True)
        if a.shape != b.shape
    ]
    if mismatched:
        raise CheckpointError(f"checkpoint {path!r} does not match the run: {mismatched[:3]}")
    return state, meta
