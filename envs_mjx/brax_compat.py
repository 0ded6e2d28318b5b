"""Running brax 0.14.2's training agents on current JAX.

The goal envs of this package are brax `Env`s, and brax's wrappers (`brax.envs.wrappers.training`)
accept them as they are. brax 0.14.2's trainers (`brax.training.agents.sac.train`, `ppo.train`,
…) additionally call `jax.device_put_replicated`, which JAX 0.10 removed, so they fail before
their first step. `install()` puts a small equivalent back:

    from envs_mjx import brax_compat
    brax_compat.install()          # once, before calling brax's trainers
    make_policy, params, _ = brax.training.agents.sac.train(
        environment=envs_mjx.make("PointUMaze"), episode_length=100, ...)

It patches the `jax` module only when the function is missing, so it is a no-op on JAX versions
that still have it (and on brax versions that no longer need it).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["install", "device_put_replicated"]


def device_put_replicated(x: Any, devices: Sequence[jax.Device]) -> Any:
    """Every leaf of the pytree `x` stacked `len(devices)` times along a new leading axis, copy
    i on `devices[i]` (the removed `jax.device_put_replicated`'s contract, which `jax.pmap`
    consumes). Leaf shape [...] → [len(devices), ...]."""
    devices = list(devices)
    if not devices:
        raise ValueError("devices must not be empty")
    sharding = jax.sharding.NamedSharding(
        jax.sharding.Mesh(np.asarray(devices), ("devices",)),
        jax.sharding.PartitionSpec("devices"),
    )

    def leaf(a):
        a = jnp.asarray(a)
        return jax.device_put(jnp.broadcast_to(a[None], (len(devices),) + a.shape), sharding)

    return jax.tree.map(leaf, x)


def install() -> bool:
    """Give `jax` a `device_put_replicated` if it has none; True if it was added."""
    if hasattr(jax, "device_put_replicated"):
        return False
    jax.device_put_replicated = device_put_replicated
    return True
