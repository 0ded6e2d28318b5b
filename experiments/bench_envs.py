"""Env throughput: env steps/s of the full vmapped `GoalEnv.step` under `lax.scan`.

    python -m experiments.bench_envs                       # point mazes, 4096/32768/131072 envs
    python -m experiments.bench_envs --quick               # CPU smoke run (tiny sizes)
    python -m experiments.bench_envs --envs PointUMaze,AntUMaze --batch 131072 --steps 200
    python -m experiments.bench_envs --envs PointUMaze --set max_contact_points=-1   # ablation
    python -m experiments.bench_envs --envs PointUMaze --batch 131072 --raw --profile build/prof

For each env and batch size: one jitted program resets the batch and scans `--steps` env steps
with uniform random actions inside the action box, drawn inside the scan. Reported: compile
time (lower + compile, no execution) and the best of `--repeats` timed executions
(block_until_ready), as env steps/s = batch·steps / seconds. Any registered env name works.
`--raw` adds a row per env with only `mjx.step` of the env's model (no actions, obs, goals or
manual wall check): the floor the env's own logic sits on. `--profile DIR` traces one more run
of each program and prints where the device time goes (`experiments/profile_trace.py`).
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp
from mujoco import mjx

import envs_mjx
from experiments import profile_trace
from experiments.benchutil import int_list, overrides, write_csv

DEFAULT_ENVS = ("PointUMaze", "PointNMaze", "PointSpiralMaze")


def make_program(env: envs_mjx.GoalEnv, batch: int, steps: int, raw: bool = False):
    """→ jitted f(key) -> (final State, sum of successes): reset `batch` envs, then `steps`
    random steps. The success sum is returned so nothing is dead code. raw: scan the env's
    `frame_skip` (1 if it has none) plain `mjx.step`s per env step from the reset state instead."""
    if raw:
        def run_raw(key):
            d = jax.vmap(env.reset)(jax.random.split(key, batch)).pipeline_state
            step = jax.vmap(lambda d: mjx.step(env.sys, d))
            substeps = getattr(env.config, "frame_skip", 1)

            def body(d, _):
                for _ in range(substeps):
                    d = step(d)
                return d, jnp.sum(d.qpos[:, 0])

            d, s = jax.lax.scan(body, d, None, length=steps)
            return d, jnp.sum(s)

        return jax.jit(run_raw)

    def run(key):  # the final State and the successes summed over every step (no trajectory)
        _, final, succ = envs_mjx.random_rollout(env, key, batch, steps,
                                                 lambda s: jnp.sum(s.info["success"]))
        return final, jnp.sum(succ)

    return jax.jit(run)


def bench_one(
    name: str, batch: int, steps: int, repeats: int, overrides: dict | None = None,
    raw: bool = False, profile_dir: str | None = None,
) -> dict:
    env = envs_mjx.make(name, **(overrides or {}))
    fn = make_program(env, batch, steps, raw)
    key = jax.random.key(0)
    t0 = time.perf_counter()
    compiled = fn.lower(key).compile()
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for r in range(repeats):
        t0 = time.perf_counter()
        out = compiled(jax.random.key(r + 1))
        jax.block_until_ready(out)
        best = min(best, time.perf_counter() - t0)
    if profile_dir:
        label = f"{name}{'_raw' if raw else ''}_{batch}"
        profile_trace.profile(lambda: compiled(key), f"{profile_dir}/{label}")
    return {
        "env": name + (" (raw mjx.step)" if raw else ""),
        "batch": batch,
        "steps": steps,
        "compile_s": round(compile_s, 2),
        "run_s": round(best, 4),
        "steps_per_s": batch * steps / best,
        "device": str(jax.devices()[0].platform),
        "overrides": " ".join(f"{k}={v!r}" for k, v in (overrides or {}).items()),
    }


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--envs", default=",".join(DEFAULT_ENVS), help="comma-separated env names")
    p.add_argument("--batch", default="4096,32768,131072", help="comma-separated batch sizes")
    p.add_argument("--steps", type=int, default=1000, help="env steps per timed run")
    p.add_argument("--repeats", type=int, default=3, help="timed runs; the best counts")
    p.add_argument("--csv", default="build/bench_envs.csv", help="CSV output path")
    p.add_argument("--quick", action="store_true", help="tiny sizes for a CPU smoke run")
    p.add_argument("--raw", action="store_true", help="add raw mjx.step rows (physics only)")
    p.add_argument("--profile", default=None, metavar="DIR", help="trace each program into DIR")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="env config override for every env (VALUE a Python literal); repeatable",
    )
    args = p.parse_args(argv)
    sets = overrides(p, args.set)

    names = [n.strip() for n in args.envs.split(",") if n.strip()]
    unknown = [n for n in names if n not in envs_mjx.names()]
    if unknown:
        p.error(f"unknown envs {unknown}; known: {', '.join(envs_mjx.names())}")
    batches = int_list(p, "--batch", args.batch)
    if not batches or min(batches) < 1 or args.steps < 1 or args.repeats < 1:
        p.error("batch sizes, --steps and --repeats must be ≥ 1")
    steps, repeats = args.steps, args.repeats
    if args.quick:
        batches, steps, repeats = [min(b, 64) for b in batches[:1]], min(steps, 20), 2

    print(f"devices: {jax.devices()}  jax {jax.__version__}  overrides: {sets}", flush=True)
    rows = []
    header = f"{'env':<34} {'batch':>8} {'steps':>6} {'compile_s':>10} {'steps/s':>14}"
    print(header)
    print("-" * len(header))
    for name in names:
        for b, raw in [(b, r) for b in batches for r in ((False, True) if args.raw else (False,))]:
            row = bench_one(name, b, steps, repeats, sets, raw, args.profile)
            rows.append(row)
            print(
                f"{row['env']:<34} {row['batch']:>8} {row['steps']:>6} "
                f"{row['compile_s']:>10.2f} {row['steps_per_s']:>14,.0f}",
                flush=True,
            )
    write_csv(args.csv, rows)
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
