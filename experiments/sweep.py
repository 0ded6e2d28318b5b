"""Jitted sweeps:  python -m experiments.sweep --env PointNMaze --seeds 8 \\
    --grid lr=1e-4,3e-4 L=0.02,0.2 [--out runs/sweep] [any TrainConfig flag]

Every (seed × hyperparameter setting) is a member of one program: the trainer's pieces
`vmap`ped (with --members map: `lax.map`ped) over a leading member axis that is sharded over
all visible devices. A grid over structural fields (network sizes, env, num_envs …) runs as a
sequence of such programs. Writes one run directory per member (its logs, its `config.json`
and its setting in `hparams.json`), `summary.csv`/`summary.md` (final success, steps to 0.9,
wall-clock over every call of a resumed sweep, failed members), `curves.png` (mean ± std over
seeds per setting; where matplotlib is installed) and `sweep.json` (the flags), from which
`--resume DIR [--total-env-steps N]` continues the sweep from its latest checkpoint.

Across processes (hosts), the same command on every process plus
`--coordinator HOST:PORT --num-processes N --process-id I` (or `--distributed`, which takes
them from the cluster: SLURM, Open MPI, …): the member axis is sharded over all processes'
devices, each process writes the run directories (and its part of each checkpoint) of the
members its devices hold, process 0 the summary and the curves. --out must be a directory every
process sees (a shared filesystem). The files are those of a one-process sweep, so such a sweep
can be resumed, read and plotted on one machine.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import time
from collections.abc import Sequence
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from jax.experimental import multihost_utils
from tqdm import tqdm

from experiments.train import Args as TrainArgs
from experiments.train import Clock, Logger, compile_up_front, config_of
from outpace_jax import checkpoint
from outpace_jax import sweep as sw
from outpace_jax.config import TrainConfig
from outpace_jax.trainer import Program, Runner, TrainState, schedule


@dataclasses.dataclass(frozen=True)
class Args(TrainArgs):
    """A sweep: --seeds N --grid name=v1,v2 ... plus any training flag."""

    seeds: int = 4  # seeds per setting (first: --seed)
    grid: tuple[str, ...] = ()  # NAME=V1,V2 … per field; settings are their product
    out: str | None = None  # sweep directory (continue one with --resume DIR)
    members: Literal["vmap", "map"] = "vmap"
    """How the program loops over members: "vmap" (fast) or "map" (each member bit for bit
    its seed alone on CPU, with XLA_FLAGS=--xla_cpu_max_isa=AVX; see trainer.over_members)."""
    coordinator: str | None = None
    """HOST:PORT of process 0 in a sweep over several processes (hosts)."""
    num_processes: int | None = None  # processes (hosts) of a multi-process sweep
    process_id: int | None = None  # this process's index in it, 0 … num_processes − 1
    distributed: bool = False
    """Join a multi-process sweep with what --coordinator/--num-processes/--process-id leave
    unset taken from the cluster (SLURM, Open MPI, TPU, JAX_COORDINATOR_ADDRESS, …)."""
    init_timeout_s: int = 300  # how long to wait for every process to connect
    heartbeat_timeout_s: int = 100
    """A process silent this long counts as dead: the coordination service names it and stops
    the others."""
    shutdown_timeout_s: int = 300  # how long a finished process waits for the others at exit
    sync_timeout_s: int = 1800
    """How long a process waits for the others to finish a round (the slowest one's compile
    included) before the sweep stops with an error."""


SWEEP_FILE = "sweep.json"  # the sweep's base config, seeds and grid, read back by --resume
HPARAMS_FILE = "hparams.json"  # a member's hyperparameter setting, beside its config.json


def save_sweep(out: str, config: TrainConfig, seeds: int, grid: Sequence[str]) -> str:
    """Write the sweep's resolved base config, seed count and grid as `<out>/sweep.json`;
    returns the path."""
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, SWEEP_FILE)
    with open(path, "w") as f:
        json.dump({"config": dataclasses.asdict(config), "seeds": seeds, "grid": list(grid)},
                  f, indent=1)
    return path


def load_sweep(out: str) -> tuple[TrainConfig, int, tuple[str, ...]] | None:
    """`save_sweep`'s (config, seeds, grid) back from `<out>/sweep.json`; None where the
    directory has none. A file that is there but unreadable is a CheckpointError naming it."""
    path = os.path.join(out, SWEEP_FILE)
    if not os.path.isfile(path):
        return None
    try:
        with open(path) as f:
            saved = json.load(f)
        return (checkpoint.config_from_dict(saved["config"]), int(saved["seeds"]),
                tuple(str(g) for g in saved["grid"]))
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise checkpoint.CheckpointError(f"sweep file {path!r} cannot be read: {e}") from e


def parse(argv: Sequence[str] | None = None) -> Args:
    """Command line → Args. With `--resume DIR` of a sweep that saved its sweep.json, the flags
    are parsed a second time with the saved config, seeds and grid as their defaults, so that a
    resume needs no flag but a new budget; a flag that changes the program is still refused,
    naming the field, when the checkpoint is restored. A sweep directory without sweep.json
    takes the flags as given."""
    args = tyro.cli(Args, args=argv)
    saved = None if args.resume is None else load_sweep(args.resume)
    if saved is None:
        return args
    config, seeds, grid = saved
    defaults = Args(**dataclasses.asdict(config), seeds=seeds, grid=grid, resume=args.resume)
    return tyro.cli(Args, args=argv, default=defaults)


def _to_meta(values: np.ndarray, cast: type) -> list:
    """Per-member values [M] (NaN: none yet) as checkpoint metadata (JSON: None for NaN)."""
    return [None if np.isnan(v) else cast(v) for v in values]


def _from_meta(meta: dict, key: str, n: int) -> np.ndarray:
    """`_to_meta`'s list under `key` back to [n] floats (all NaN where the metadata lacks it)."""
    return np.array([np.nan if v is None else v for v in meta.get(key, [None] * n)], float)


def init_members(program: Program, mems: list[sw.Member], sharding: jax.sharding.Sharding,
                 members: Literal["vmap", "map"] = "vmap") -> tuple[Runner, TrainState]:
    """The Runner over `mems` and their initial TrainState (leading member axis, laid out by
    `sharding`); refuses, before allocating, a program whose states do not fit the devices."""
    runner = Runner(program, batched=True, sharding=sharding, members=members)
    keys, hp = sw.member_inputs(program.default_hparams(), mems)
    one_hp = jax.tree.map(lambda x: x[0], hp)
    sw.check_memory(sw.state_bytes(program.init, keys[0], one_hp), len(mems))
    keys, hp = sw.put_members((keys, hp), sharding)
    return runner, runner.init(keys, hp)


def run_program(config: TrainConfig, settings: list[dict], seeds: int, out: str,
                resume: bool = False, progress: bool = True, members: str = "vmap",
                time_limit_s: float | None = None, sync_timeout_s: int = 1800,
                compile_threads: int = 0) -> list[dict]:
    """One program: all members of `settings × seeds`; returns one summary row per member
    (every member's, on every process). Each process writes the run directories of the members
    its devices hold. time_limit_s: stop after this much wall-clock (checkpoint, final eval,
    summary rows) so a time-boxed sweep still ends with results and can be resumed; with
    `eval_with_collect` such a stop skips the final eval (the resumed call's first collect
    makes it) and its summary rows show the last logged evaluation.
    sync_timeout_s: how long to wait for the other processes at the end of a round.
    compile_threads: > 0, compile every program before the first round, this many at a time
    (`Runner.precompile`); 0, each when first called."""
    program = Program(config)
    pad_to = None
    if resume and (saved := checkpoint.latest_meta(out)) is not None:
        pad_to = saved.get("members")  # padded for the device count it ran on
    mems = sw.members(seeds, settings, jax.device_count(), first_seed=config.seed,
                      pad_to=pad_to)
    sharding = sw.member_sharding(len(mems))
    mine = set(sw.local_members(sharding, len(mems)))
    if jax.process_count() > 1:  # which log to read for which member
        print(f"process {jax.process_index()} of {jax.process_count()} holds members "
              f"{sorted(mine)} of {len(mems)} (process 0 runs jax's coordination service)",
              flush=True)
    clock = Clock()
    runner, state = init_members(program, mems, sharding, members)
    start = 0
    failed = np.zeros(len(mems), bool)
    reached = np.full(len(mems), np.nan)  # env steps at first eval success ≥ 0.9
    success = np.full(len(mems), np.nan)  # the last eval success (the progress bar's)
    if resume:
        state, meta = checkpoint.restore(out, state, config=config)  # refuses another config
        start, failed = meta["round"], np.asarray(meta["failed"], bool)
        # what the summary and the bar need of the earlier calls (absent in older checkpoints)
        reached, success = (_from_meta(meta, k, len(mems)) for k in ("reached", "success"))
        clock.earlier_s = meta.get("wall_s", 0.0)
    per_round = config.num_envs * program.T
    dirs = [os.path.join(out, m.name) for m in mems]
    logs = []
    for i, (m, d) in enumerate(zip(mems, dirs, strict=True)):
        if m.padding or i not in mine:
            logs.append(None)
            continue
        os.makedirs(d, exist_ok=True)
        # the member's own config (its seed) as a run's, readable by checkpoint.load_config,
        # and its hyperparameter setting beside it
        checkpoint.save_config(d, dataclasses.replace(config, seed=m.seed))
        with open(os.path.join(d, HPARAMS_FILE), "w") as f:
            json.dump(dict(m.overrides), f, indent=1)
        logs.append(Logger(d, start * per_round if resume else None))
    n_rounds = -(-config.total_env_steps // per_round)
    lead = jax.process_index() == 0
    if compile_threads:  # every program the rounds call, before the first round (the final
        # evaluation's too, unless a time limit may stop the run before it: see below)
        compile_up_front(runner, state, config, range(start, n_rounds), compile_threads,
                         evaluate=time_limit_s is None or not config.eval_with_collect,
                         show=lead and progress)
    bar = tqdm(total=n_rounds, initial=start, unit="round", disable=not (progress and lead))
    last_ckpt = start * per_round
    padding = np.array([m.padding for m in mems])

    def record(r: int, metrics: dict) -> None:
        """Round r's numbers to the host, the members' logs and the progress bar."""
        # Every member's numbers on every process: `failed` (checkpointed) and the summary
        # need all of them; each process then writes only its own members' files.
        host = _gathered(metrics, f"{out} round {r}", sync_timeout_s)
        goals = host.pop("goals")
        steps = (r + 1) * per_round
        wall = clock.run_s()
        for i, log in enumerate(logs):
            row = {k: float(v[i]) for k, v in host.items()}
            # A member whose numbers went non-finite is marked failed; the others go on.
            failed[i] |= not all(np.isfinite(v) for v in row.values())
            if "eval/success_rate" in row:
                success[i] = row["eval/success_rate"]
                if np.isnan(reached[i]) and success[i] >= 0.9:
                    reached[i] = row["eval/env_steps"]  # the evaluated policy's
            if log is not None:
                log.write({"round": r, "env_steps": steps, "wall_s": wall, **row,
                           "failed": bool(failed[i]), "goals": goals[i].round(3).tolist()})
        shown = success[~failed & ~padding & ~np.isnan(success)]
        bar.update(1)
        bar.set_postfix(steps=steps, success=f"{shown.mean():.2f}" if shown.size else "—",
                        failed=int(failed.sum()))

    pending = None
    steps = start * per_round  # env steps done per member, this call's rounds included
    for r in range(start, n_rounds):
        state, metrics = runner.train_round(state, schedule(config, r))
        # The goals are copied out because the next round donates the state.
        metrics = {**metrics, "goals": jnp.copy(state.goals)}
        # Round r is queued before round r − 1's numbers are read (dispatch is asynchronous),
        # so the device works on it while the host logs instead of waiting for the host.
        if pending is not None:
            record(*pending)
        pending = (r, metrics)
        steps = (r + 1) * per_round
        # Process 0's clock decides, so that every process stops after the same round.
        out_of_time = time_limit_s is not None and bool(multihost_utils.broadcast_one_to_all(
            np.bool_(clock.call_s() > time_limit_s)))
        if steps - last_ckpt >= config.checkpoint_every or r == n_rounds - 1 or out_of_time:
            record(*pending)  # the checkpoint's `failed` and the logs reach round r
            pending = None
            checkpoint.save(out, steps, state, {
                "round": r + 1, "failed": failed.tolist(), "config": dataclasses.asdict(config),
                "members": len(mems), "wall_s": clock.run_s(),
                "reached": _to_meta(reached, int), "success": _to_meta(success, float)})
            last_ckpt = steps
        if out_of_time:
            if lead:
                print(f"time limit {time_limit_s:.0f} s reached after {steps:,} env steps per "
                      f"member; resume with --resume {out}")
            break
    bar.close()
    # A stop at the time limit with the evaluations inside the collects skips the final
    # evaluation: the resumed call's first collect evaluates this policy where the schedule
    # does (and a resume drops a stop's final record), so one here would only add the
    # standalone program's compilation to every call; the summary shows the last logged one.
    final = None
    if steps >= n_rounds * per_round or not config.eval_with_collect:
        final = _gathered(runner.evaluate(state), f"{out} final", sync_timeout_s)
        # The final evaluation counts as the others do (`records.evaluations`): it is the only
        # one of the last policy where the evaluations ride in the next round's collect.
        late = np.isnan(reached) & (final["eval/success_rate"] >= 0.9)
        reached[late] = steps
    wall = clock.run_s()
    rows = []
    for i, (m, log) in enumerate(zip(mems, logs, strict=True)):
        if m.padding:
            continue
        if log is not None:
            # The summary's final evaluation, in the member's own log as a single run writes
            # it (`final`: a resume drops it; `records.evaluations` counts it only where it
            # measured a later policy than the last logged evaluation).
            if final is not None:
                log.write({"env_steps": steps, "wall_s": wall,
                           **{k: float(v[i]) for k, v in final.items()}, "final": True})
            log.close()
        rows.append({"member": m.name, "setting": m.setting, "seed": m.seed,
                     "final_success": float(success[i] if final is None
                                            else final["eval/success_rate"][i]),
                     "steps_to_0.9": None if np.isnan(reached[i]) else int(reached[i]),
                     "wall_s": round(wall, 1), "failed": bool(failed[i]), "dir": dirs[i]})
    # Process 0 reads every member's metrics for the curves: all files closed first.
    with _with_the_others("waiting for every run directory to be written"):
        sw.barrier(f"{out} run directories written", sync_timeout_s)
    return rows


@contextlib.contextmanager
def _with_the_others(what: str):
    """A step that waits for the other processes; its error, when one of them died or hangs,
    says so (the error text names the process: jax's coordination service knows which one
    stopped sending heartbeats or missed the barrier, and stops this process too)."""
    try:
        yield
    except jax.errors.JaxRuntimeError as e:
        if jax.process_count() == 1:
            raise
        raise RuntimeError(
            f"sweep process {jax.process_index()} of {jax.process_count()}: {what} failed, so "
            f"another process of this sweep has died, hangs or is unreachable: {e}") from e


def _gathered(tree, name: str, timeout_s: int) -> dict:
    with _with_the_others(f"gathering the members' metrics ({name})"):
        return sw.gather(tree, name, timeout_s)


def aggregate(out: str, rows: list[dict]) -> None:
    """summary.csv, summary.md and curves.png (mean ± std over seeds per setting); the curves
    only where matplotlib is installed (a compute node may lack it; `experiments.report`
    draws them from the member files anywhere)."""
    keys = ["member", "setting", "seed", "final_success", "steps_to_0.9", "wall_s", "failed"]
    with open(os.path.join(out, "summary.csv"), "w") as f:
        f.write(",".join(keys) + "\n")
        for r in rows:
            f.write(",".join(str(r[k]) for k in keys) + "\n")
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(str(r[k]) for k in keys) + " |" for r in rows]
    with open(os.path.join(out, "summary.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    try:
        import matplotlib
    except ImportError:
        print(f"curves.png not drawn: matplotlib is not installed ({out})")
        return
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments.records import evaluations, load_records

    fig, ax = plt.subplots(figsize=(6, 4))
    for setting in dict.fromkeys(r["setting"] for r in rows):
        curves = []
        for r in rows:
            if r["setting"] != setting or r["failed"]:
                continue
            ev = [(step, x["eval/success_rate"])
                  for step, x in evaluations(load_records(r["dir"]))]
            curves.append(np.asarray(ev))
        if not curves:
            continue
        n = min(len(c) for c in curves)
        stack = np.stack([c[:n] for c in curves])
        x, mean, std = stack[0, :, 0], stack[:, :, 1].mean(0), stack[:, :, 1].std(0)
        ax.plot(x, mean, label=f"{setting} (n={len(curves)})")
        ax.fill_between(x, np.clip(mean - std, 0, 1), np.clip(mean + std, 0, 1), alpha=0.2)
    ax.set(xlabel="env steps", ylabel="eval success rate", ylim=(-0.05, 1.05))
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "curves.png"), dpi=120)
    plt.close(fig)


def main() -> None:
    args = parse()
    if args.distributed or any(x is not None for x in (args.coordinator, args.num_processes,
                                                        args.process_id)):
        sw.init_distributed(args.coordinator, args.num_processes, args.process_id,
                            init_timeout_s=args.init_timeout_s,
                            heartbeat_timeout_s=args.heartbeat_timeout_s,
                            shutdown_timeout_s=args.shutdown_timeout_s)
    lead = jax.process_index() == 0
    say = print if lead else (lambda *a, **k: None)
    base = config_of(args)
    if args.resume is None and args.out is None and jax.process_count() > 1:
        raise ValueError("a sweep over several processes needs --out (one directory for all)")
    out = args.resume or args.out or os.path.join(
        "runs", f"sweep-{base.env}-{time.strftime('%Y%m%d-%H%M%S')}")
    programs, settings = sw.split_grid(sw.parse_grid(list(args.grid)))
    if lead and args.resume is None:
        save_sweep(out, base, args.seeds, args.grid)
    if len(programs) > 1:
        say(f"{len(programs)} structural settings ({', '.join(map(str, programs))}): they "
            "change the program's shapes, so they run one after another")
    rows = []
    for i, overrides in enumerate(programs):
        config = dataclasses.replace(base, **overrides)
        sub = out if len(programs) == 1 else os.path.join(out, f"program{i}")
        say(f"program {i}: {overrides or 'base config'} × {len(settings)} settings × "
            f"{args.seeds} seeds on {jax.device_count()} device(s) of {jax.process_count()} "
            f"process(es) → {sub}")
        prog_rows = run_program(config, settings, args.seeds, sub,
                                resume=args.resume is not None, time_limit_s=args.time_limit_s,
                                members=args.members, sync_timeout_s=args.sync_timeout_s,
                                compile_threads=args.compile_threads)
        for r in prog_rows:
            r["setting"] = "-".join(filter(None, [
                "-".join(f"{k}={v}" for k, v in overrides.items()), r["setting"]]))
        rows += prog_rows
    if lead:
        # again now that the checkpoints accepted it: a resume's new budget is the next default
        save_sweep(out, base, args.seeds, args.grid)
        aggregate(out, rows)
        with open(os.path.join(out, "summary.md")) as f:
            print(f.read())


if __name__ == "__main__":
    main()
