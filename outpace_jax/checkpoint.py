"""Orbax checkpoints of a whole `TrainState` (networks, optimiser states, targets, temperature,
buffers, curriculum pool, RNG), with host metadata beside them.

Layout: `<run_dir>/config.json` (the resolved `TrainConfig` of the run),
`<run_dir>/checkpoints/<env_steps>/` (orbax) and `.../<env_steps>.json` (host metadata: round
index, the config as a dict). A checkpoint is written to a temporary name and renamed by orbax,
so an interrupted save never replaces a good one; `latest` skips directories orbax did not finish.

Resuming continues the run's own config: `resume_config` takes the saved one and lets a caller
change only the fields in `SAFE_OVERRIDES` (they change neither the program nor its random
stream); any other difference is a ValueError naming the field and both values, so a resumed
run never silently continues with other settings.
"""

from __future__ import annotations

import dataclasses
import json
import os
import typing
from typing import Any

import jax
import orbax.checkpoint as ocp

from outpace_jax.config import TrainConfig, field_types, resolve

__all__ = ["CheckpointError", "SAFE_OVERRIDES", "check_config", "config_from_dict", "latest",
           "latest_meta", "load_config", "restore", "resume_config", "save", "save_config",
           "steps"]

# Fields a resumed run may change: the budget, how often it checkpoints and evaluates (evaluation
# draws from a key folded out of the state's and leaves the state alone), and where it writes.
SAFE_OVERRIDES = ("total_env_steps", "checkpoint_every", "eval_every", "run_dir")

# Fields that older runs saved and that no longer exist (they had no effect on training).
_REMOVED_FIELDS = ("log_every_rounds",)

CONFIG_FILE = "config.json"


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


def steps(run_dir: str) -> list[int]:
    """The completed checkpoint steps under run_dir (those with their metadata), ascending."""
    root = _root(run_dir)
    if not os.path.isdir(root):
        return []
    return sorted(int(d) for d in os.listdir(root)
                  if d.isdigit() and os.path.isfile(os.path.join(root, d + ".json")))


def latest(run_dir: str) -> int | None:
    """Largest completed checkpoint step under run_dir, or None."""
    done = steps(run_dir)
    return done[-1] if done else None


def latest_meta(run_dir: str) -> dict | None:
    """Host metadata of the latest checkpoint under run_dir, or None."""
    step = latest(run_dir)
    if step is None:
        return None
    with open(os.path.join(_root(run_dir), f"{step}.json")) as f:
        return json.load(f)


def restore(run_dir: str, target: Any, step: int | None = None,
            config: TrainConfig | None = None) -> tuple[Any, dict]:
    """Restore into the structure (and shardings) of `target`, e.g. a freshly initialised state.

    Raises CheckpointError naming the path when nothing is there, when the tree or shapes do
    not match `target`, or when the files are damaged. With `config`, the config stored in the
    checkpoint's metadata must equal it up to `SAFE_OVERRIDES` (`check_config`'s ValueError
    otherwise); checkpoints without a stored config dict (older runs) are not compared.
    """
    done = steps(run_dir)
    if not done:
        raise CheckpointError(f"no checkpoint under {_root(run_dir)!r}")
    step = done[-1] if step is None else step
    if step not in done:
        raise CheckpointError(f"no checkpoint at step {step} under {_root(run_dir)!r}; "
                              f"there are {done}")
    path = os.path.join(_root(run_dir), str(step))
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target)
    try:
        with ocp.StandardCheckpointer() as ckpt:
            # The tree and shapes are compared with the saved metadata before anything is read:
            # an orbax restore into other shapes fails part-way and leaves its other reads
            # pending, to be torn down later in whatever code is running then.
            _check_tree(path, ocp.tree.to_flat_dict(ckpt.metadata(path).item_metadata.tree),
                        ocp.tree.to_flat_dict(abstract))
            state = ckpt.restore(path, abstract)
        with open(path + ".json") as f:
            meta = json.load(f)
    except CheckpointError:
        raise
    except Exception as e:  # orbax raises many kinds; one clear error for the caller
        raise CheckpointError(f"checkpoint {path!r} cannot be restored: {e}") from e
    if config is not None and isinstance(meta.get("config"), dict):
        check_config(config_from_dict(meta["config"]), config, where=f"checkpoint {path!r}")
    return state, meta


def _check_tree(path: str, saved: dict, wanted: dict) -> None:
    """CheckpointError unless the flat trees (key path → leaf with a shape) of the checkpoint
    and of the run hold the same leaves at the same shapes; names up to 3 of each difference."""
    name = "/".join
    only_saved = [name(k) for k in sorted(set(saved) - set(wanted))]
    only_run = [name(k) for k in sorted(set(wanted) - set(saved))]
    shapes = [(name(k), tuple(saved[k].shape), tuple(wanted[k].shape))
              for k in sorted(set(saved) & set(wanted))
              if tuple(saved[k].shape) != tuple(wanted[k].shape)]
    if only_saved or only_run or shapes:
        raise CheckpointError(
            f"checkpoint {path!r} does not match the run:"
            + (f" leaves only in the checkpoint {only_saved[:3]}" if only_saved else "")
            + (f" leaves only in the run {only_run[:3]}" if only_run else "")
            + (f" shapes (leaf, checkpoint, run) {shapes[:3]}" if shapes else ""))


# ---- the run's config ------------------------------------------------------------------------
def config_from_dict(d: dict) -> TrainConfig:
    """A `TrainConfig` from its JSON form (lists back to tuples). Fields that older versions
    wrote and that were since removed are dropped; unknown keys raise ValueError naming them."""
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(d) - known - set(_REMOVED_FIELDS))
    if unknown:
        raise ValueError(f"unknown TrainConfig fields {unknown}")
    hints = field_types(TrainConfig)
    kw = {}
    for k, v in d.items():
        if k not in known:
            continue
        if isinstance(v, list) and typing.get_origin(hints[k]) is tuple:
            v = tuple(v)
        kw[k] = v
    return TrainConfig(**kw)


def save_config(run_dir: str, config: TrainConfig) -> str:
    """Write `config` as `<run_dir>/config.json`; returns the path."""
    path = os.path.join(run_dir, CONFIG_FILE)
    with open(path, "w") as f:
        json.dump(dataclasses.asdict(config), f, indent=1)
    return path


def load_config(run_dir: str) -> TrainConfig:
    """The config a run saved in `<run_dir>/config.json`; CheckpointError naming the path when it
    is missing or unreadable."""
    path = os.path.join(run_dir, CONFIG_FILE)
    try:
        with open(path) as f:
            return config_from_dict(json.load(f))
    except (OSError, ValueError, TypeError) as e:  # missing, not JSON, or not a TrainConfig
        raise CheckpointError(f"run config {path!r} cannot be read: {e}") from e


def check_config(saved: TrainConfig, requested: TrainConfig,
                 where: str = "the saved run") -> None:
    """Raise ValueError naming every field outside `SAFE_OVERRIDES` where `requested` differs
    from `saved` (both resolved first, so `None` and the default it stands for agree), with
    both values."""
    saved, requested = resolve(saved), resolve(requested)
    diff = [
        f"{f.name}: {getattr(saved, f.name)!r} in {where}, {getattr(requested, f.name)!r} now"
        for f in dataclasses.fields(TrainConfig)
        if f.name not in SAFE_OVERRIDES and getattr(saved, f.name) != getattr(requested, f.name)
    ]
    if diff:
        raise ValueError(
            "a resumed run keeps its config; only "
            f"{', '.join(SAFE_OVERRIDES)} may change. Differences: " + "; ".join(diff)
        )


def resume_config(run_dir: str, requested: TrainConfig | None = None) -> TrainConfig:
    """The config to continue the run in `run_dir` with: the saved one, with `requested`'s
    values of `SAFE_OVERRIDES` when given (any other difference: `check_config`'s ValueError)."""
    saved = load_config(run_dir)
    if requested is None:
        return saved
    check_config(saved, requested)
    return dataclasses.replace(saved, **{k: getattr(requested, k) for k in SAFE_OVERRIDES})
