"""Sweeps as one program: members (seed × hyperparameter setting) stacked on a leading axis,
every piece of the trainer `vmap`ped (or `lax.map`ped: `trainer.over_members`) over it, and
that axis sharded over the visible devices.

Memory: every member owns its replay buffers (main, post-success, B_f), so a sweep's state
grows linearly with members: `state_bytes` of one member × members / devices on each device,
checked by `check_memory` before anything is allocated. Official preset, per member
(`state_bytes`): PointUMaze 0.22 GiB at the 3M-transition main buffer (0.13 GiB at 1M),
AntUMaze 0.58 GiB (0.28), SawyerPegPush 0.28 GiB (0.15).

What may vary inside one program: the fields of `HParams` (numeric pytree leaves) and the seed.
Everything else (network sizes, env, horizons, buffer sizes, schedule) changes the program's
structure, so a grid over such fields runs as a sequence of programs (`split_grid`).
Many processes (hosts): `init_distributed` first; every process then builds the same member
list, `member_sharding` spans all processes' devices (`jax.devices()`), `put_members` makes the
global arrays from the host data every process holds in full, `local_members` says which
members this process's devices hold (the ones whose files it writes) and `gather` brings every
member's metrics to every process. A single process is the same code with one process.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from outpace_jax.config import SWEEPABLE, HParams, TrainConfig

__all__ = [
    "ALIASES",
    "barrier",
    "Member",
    "member_sharding",
    "parse_grid",
    "split_grid",
    "stack_hparams",
    "state_bytes",
    "check_memory",
    "gather",
    "init_distributed",
    "local_members",
    "put_members",
]

# Short names accepted on the command line.
ALIASES = {"lr": "sac_lr", "alpha": "alpha_init", "c": "guidance_c", "eps": "sac_adam_eps"}


@dataclasses.dataclass(frozen=True)
class Member:
    index: int
    seed: int
    overrides: tuple[tuple[str, float], ...]  # HParams overrides of this member
    padding: bool = False  # filler to make the member count divide the device count

    @property
    def name(self) -> str:
        tag = "-".join(f"{k}={v:g}" for k, v in self.overrides) or "default"
        return f"{self.index:03d}_{tag}_s{self.seed}"

    @property
    def setting(self) -> str:
        return "-".join(f"{k}={v:g}" for k, v in self.overrides) or "default"


def parse_grid(items: list[str]) -> dict[str, list[str]]:
    """["lr=1e-4,3e-4", "L=0.02"] → {"sac_lr": ["1e-4", "3e-4"], "L": ["0.02"]}."""
    grid: dict[str, list[str]] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"grid entry {item!r} must look like name=v1,v2")
        name, values = item.split("=", 1)
        name = ALIASES.get(name.strip(), name.strip())
        vals = [v for v in values.split(",") if v]
        if not vals:
            raise ValueError(f"grid entry {item!r} has no values")
        grid[name] = vals
    return grid


def split_grid(grid: dict[str, list[str]]) -> tuple[list[dict], list[dict[str, float]]]:
    """Split a grid into structural settings (one program each: list of TrainConfig field
    overrides) and in-program hyperparameter settings (list of HParams overrides)."""
    config_fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    hp = {k: v for k, v in grid.items() if k in SWEEPABLE}
    structural = {k: v for k, v in grid.items() if k not in SWEEPABLE}
    for k in structural:
        if k not in config_fields:
            raise ValueError(
                f"grid field {k!r} is neither a hyperparameter ({', '.join(SWEEPABLE)}) nor a "
                f"TrainConfig field")

    def cast(field, text):
        default = field.default
        if isinstance(default, bool):
            return text.lower() in ("1", "true", "yes")
        if isinstance(default, int) and not isinstance(default, bool):
            return int(text)
        if isinstance(default, float):
            return float(text)
        if isinstance(default, tuple):
            return tuple(int(x) for x in text.split("x"))
        return text

    programs = [dict(zip(structural, combo, strict=True))
                for combo in itertools.product(*structural.values())]
    programs = [{k: cast(config_fields[k], v) for k, v in p.items()} for p in programs]
    settings = [dict(zip(hp, (float(x) for x in combo), strict=True))
                for combo in itertools.product(*hp.values())]
    return programs, settings


def members(seeds: int, settings: list[dict[str, float]], n_devices: int,
            first_seed: int = 0, pad_to: int | None = None) -> list[Member]:
    """Every (setting × seed), padded with copies of the last one to a multiple of n_devices.
    pad_to: the member count of a checkpoint being resumed, which was padded for the device
    count it ran on (e.g. 2 hosts × 8 GPUs): pad to that instead, if it divides evenly."""
    out = [Member(i, first_seed + s, tuple(sorted(setting.items())))
           for i, (setting, s) in enumerate(itertools.product(settings, range(seeds)))]
    pad = (-len(out)) % n_devices
    if pad_to is not None:
        if pad_to < len(out) or pad_to % n_devices:
            raise ValueError(
                f"the checkpoint holds {pad_to} members, which neither covers this grid's "
                f"{len(out)} members nor divides over {n_devices} devices")
        pad = pad_to - len(out)
    last = out[-1]
    out += [dataclasses.replace(last, index=len(out) + j, padding=True) for j in range(pad)]
    return out


def stack_hparams(base: HParams, members_: list[Member]) -> HParams:
    """HParams with a leading [M] axis: each member's overrides on top of `base`."""
    rows = []
    for m in members_:
        vals = {k: np.asarray(v, np.float32) for k, v in dataclasses.asdict(base).items()}
        for k, v in m.overrides:
            vals[k] = np.asarray(v, np.float32)
        rows.append(vals)
    return HParams(**{k: jnp.asarray(np.stack([r[k] for r in rows])) for k in rows[0]})


def member_inputs(base: HParams, members_: list[Member]) -> tuple[jax.Array, HParams]:
    """The members' init inputs: keys [M, 2] (each member's seed) and `stack_hparams`'s [M]."""
    keys = jnp.stack([jax.random.PRNGKey(m.seed) for m in members_])
    return keys, stack_hparams(base, members_)


def member_sharding(n_members: int) -> NamedSharding:
    """Shard the leading member axis over every device of every process (n_members must divide
    evenly). jax.devices() lists the devices in process order, so process p holds a contiguous
    block of members."""
    devices = np.asarray(jax.devices())
    if n_members % devices.size:
        raise ValueError(f"{n_members} members do not divide over {devices.size} devices; pad")
    return NamedSharding(Mesh(devices, ("sweep",)), PartitionSpec("sweep"))


def local_members(sharding: NamedSharding, n_members: int) -> list[int]:
    """Indices of the members this process's devices hold (their files are its to write)."""
    rows = set()
    for index in sharding.addressable_devices_indices_map((n_members,)).values():
        rows.update(range(*index[0].indices(n_members)))
    return sorted(rows)


def put_members(tree, sharding: NamedSharding):
    """Global arrays with the member axis sharded, from host values every process holds in
    full (each process builds the same member list): each device takes its own rows."""
    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree.map(put, tree)


def barrier(name: str, timeout_s: int) -> None:
    """Wait (at most timeout_s) until every process reaches `name`, a name used once: the
    coordination service's barrier, not a device collective. Before a collective it makes the
    processes arrive together: CPU (gloo) collectives give up after 30 s of waiting for a
    process still compiling. A no-op in one process."""
    ocp.multihost.get_barrier_sync_fn()(key=name, timeout_ms=timeout_s * 1000)


def gather(tree, name: str, timeout_s: int) -> dict:
    """Every member's values as numpy on every process (a round's metrics: small), after the
    barrier `name`. One process: just the transfer to the host."""
    barrier(name, timeout_s)
    return multihost_utils.process_allgather(tree, tiled=True)


def init_distributed(coordinator: str | None = None, num_processes: int | None = None,
                     process_id: int | None = None, init_timeout_s: int = 300,
                     heartbeat_timeout_s: int = 100, shutdown_timeout_s: int = 300) -> None:
    """`jax.distributed.initialize` with every wait capped: connecting (init_timeout_s), a
    process that stops sending heartbeats (heartbeat_timeout_s: the coordination service then
    names it and stops every other process, also one blocked in a collective) and the exit
    barrier (shutdown_timeout_s). Arguments left None come from the cluster (SLURM, Open MPI,
    TPU, or JAX_COORDINATOR_ADDRESS …), as `jax.distributed.initialize()` reads them. Must run
    before anything touches a device."""
    # CPU collectives between processes (the metric gathers; tests run 2 local processes).
    # Accelerators use their own (NCCL), so this only matters on the CPU backend.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=coordinator, num_processes=num_processes, process_id=process_id,
        initialization_timeout=init_timeout_s, heartbeat_timeout_seconds=heartbeat_timeout_s,
        shutdown_timeout_seconds=shutdown_timeout_s)


def state_bytes(init_fn, rng: jax.Array, hp: HParams) -> int:
    """Bytes of one member's TrainState, from shapes alone (nothing is allocated)."""
    shapes = jax.eval_shape(init_fn, rng, hp)
    return sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(shapes))


def device_memory() -> int | None:
    """Bytes one device can hold, where the backend says (GPU/TPU); None on CPU. A local device:
    another process's devices report nothing here."""
    stats = jax.local_devices()[0].memory_stats() or {}
    return stats.get("bytes_limit")


def check_memory(per_member: int, n_members: int, headroom: float = 0.6) -> None:
    """Raise before allocation when the members' states would not fit: the states of
    n_members / n_devices members must stay under `headroom` of one device's memory (the rest
    is for activations and XLA's temporaries)."""
    limit = device_memory()
    if limit is None:
        import psutil

        limit = psutil.virtual_memory().available
    per_device = per_member * -(-n_members // jax.device_count())
    if per_device > headroom * limit:
        raise MemoryError(
            f"sweep needs {per_device / 2**30:.2f} GiB of state per device "
            f"({n_members} members × {per_member / 2**30:.3f} GiB over {jax.device_count()} "
            f"devices) but only {headroom:.0%} of {limit / 2**30:.1f} GiB is allowed; shrink "
            f"buffer_capacity or the number of members")
