"""Where a training round's time goes: each jitted piece of `Runner`, for 1 and for S seeds.

    python -m experiments.bench_trainer                        # PointUMaze, full sizes, seeds 1,16
    python -m experiments.bench_trainer --quick                # CPU smoke run (tiny sizes)
    python -m experiments.bench_trainer --env PointNMaze --seeds 1,4,16 --utd 0.5
    python -m experiments.bench_trainer --seeds 16 \
        --set cnml_outer_points=255 --set sac_dtype=bfloat16
    python -m experiments.bench_trainer --env AntUMaze --preset official --seeds 5 \
        --steps 1000000 --set num_envs=20 --compile-threads 1,16   # compilation only

For each seed count S the script builds the trainer's `Runner` (vmapped over S members when
S > 1), fills the buffers with two random-action rounds and one meta-NML epoch, then times every
piece of a round — propose, collect (E·T env steps), `sac_updates(n)` with n = utd·E·T, one f_φ
block, one meta-NML epoch, evaluation — as the best of `--repeats` calls after a warm-up call,
each piece compiled ahead of it (columns compile_s, first_s). The last columns project a whole
run from the reference schedule (`calls_per_round`): per round 1 / goal_every_rounds proposals,
1 collect, n SAC updates, E·T/f_every f_φ blocks, E·T/cnml_every meta-NML epochs,
E·T/eval_every evaluations (at most 1; with `--set eval_with_collect=True` as that share of the
collects, which run the evaluation's episodes in their own batch: row "collect+eval"; the form
not in use is timed too, at weight 0; with `--set interleave_updates=True` the collects make
the round's SAC updates, and the row "sac x<n>" is left out). `--set FIELD=VALUE` overrides any
TrainConfig field; `--profile DIR` traces one more call of each piece. `--compile-threads`
times instead `Runner.precompile` of every piece the run calls, per thread count.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import jax
import numpy as np

from experiments import profile_trace
from experiments.benchutil import int_list, overrides, write_csv
from experiments.train import compile_up_front
from outpace_jax import curricula
from outpace_jax.config import HParams, TrainConfig, cpu_smoke, resolve
from outpace_jax.trainer import Program, Runner, horizon, sac_updates_per_round


def _compiled(fn, state):
    """(fn compiled for state ahead of its first call, seconds). "compiled" is printed at once,
    so that a run stopped by a time limit shows whether compilation or the call did not
    finish. A fn that is not jitted comes back as it is (0 s: its first call compiles)."""
    if not hasattr(fn, "lower"):
        return fn, 0.0
    t0 = time.perf_counter()
    fn = fn.lower(state).compile()
    seconds = time.perf_counter() - t0
    print(f"    compiled in {seconds:.1f} s", flush=True)
    return fn, seconds


def _timed(fn, state, repeats):
    """(state, first call s, best call s). fn donates its state argument."""
    t0 = time.perf_counter()
    state, out = fn(state)
    jax.block_until_ready((state, out))
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, out = fn(state)
        jax.block_until_ready((state, out))
        best = min(best, time.perf_counter() - t0)
    return state, first, best


def calls_per_round(config: TrainConfig) -> dict[str, float]:
    """Calls of each piece per round once the seed steps are over, on the reference schedule
    (`trainer.schedule`): a proposal every `goal_every_rounds` rounds (none for a curriculum
    that does not propose), one collect and one SAC call, E·T/f_every f_φ blocks (where f_φ
    trains), E·T/cnml_every meta-NML epochs (where meta-NML trains), E·T/eval_every
    evaluations."""
    config = resolve(config)
    cur = curricula.get(config.curriculum)
    per_round = config.num_envs * horizon(config)
    # A round evaluates at most once, whatever the multiples of eval_every it holds.
    evals = min(1.0, per_round / config.eval_every)
    fused = config.eval_with_collect
    return {
        "propose": float(cur.proposes) / config.goal_every_rounds,
        "collect": 1.0 - evals * fused,
        "collect_evaluate": evals * fused,
        # with interleave_updates the collects make them (`Runner.pieces`)
        "sac": float(bool(sac_updates_per_round(config)) and not config.interleave_updates),
        "f_phi": float(cur.learns_potential or config.reward == "potential")
        * per_round / config.f_every,
        "cnml_epoch": float(cur.learns_cnml) * per_round / config.cnml_every,
        "evaluate": evals * (not fused),
    }


def bench_config(env: str, preset: str, utd: float | None, sets: dict, quick: bool,
                 defaults: dict | None = None) -> TrainConfig:
    """The benchmarked config: the preset's, then the script's `defaults`, then `--quick`'s
    cpu_smoke sizes, then what the command line names explicitly (`--utd` unless None, every
    `--set`), which wins over `--quick`'s sizes."""
    config = TrainConfig(env=env, preset=preset, **(defaults or {}))
    if quick:
        config = cpu_smoke(config)
    explicit = {**({} if utd is None else {"utd": utd}), **sets}
    return resolve(dataclasses.replace(config, **explicit))


def add_run_args(p: argparse.ArgumentParser, preset: str, set_help: str = "") -> None:
    """The options that name the benchmarked run (this script's and roofline's): --env,
    --preset (default `preset`), --seeds, --utd, --quick, --set; `run_from_args` reads them."""
    p.add_argument("--env", default="PointUMaze")
    p.add_argument("--preset", default=preset, choices=("paper", "official"))
    p.add_argument("--seeds", default="1,16", help="comma-separated member counts")
    p.add_argument("--utd", type=float, default=None,
                   help="SAC updates per env step (default: 1; --quick's 0.25)")
    p.add_argument("--quick", action="store_true", help="cpu_smoke sizes, 2 members at most")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="TrainConfig override (VALUE a Python literal); repeatable" + set_help)


def run_from_args(p: argparse.ArgumentParser, args: argparse.Namespace,
                  defaults: dict | None = None) -> tuple[TrainConfig, list[int]]:
    """(`bench_config` of the `add_run_args` options, the member counts: at most 2 each with
    --quick); a bad --seeds or --set is a parser error."""
    seed_list = int_list(p, "--seeds", args.seeds)
    if not seed_list or min(seed_list) < 1:
        p.error(f"--seeds {args.seeds!r}: member counts must be >= 1")
    sets = overrides(p, args.set, allowed={f.name for f in dataclasses.fields(TrainConfig)})
    config = bench_config(args.env, args.preset, args.utd, sets, args.quick, defaults)
    return config, [min(s, 2) for s in seed_list] if args.quick else seed_list


def setup(config: TrainConfig, seeds: int) -> tuple[Program, Runner, jax.Array, HParams, int]:
    """(program, runner, init keys, hparams, SAC updates per round) of the benchmarked run:
    the Runner vmapped over `seeds` members when seeds > 1, every member at the default
    hyperparameters."""
    program = Program(config)
    runner = Runner(program, batched=seeds > 1)
    hp = program.default_hparams()
    if seeds > 1:
        keys = jax.random.split(jax.random.PRNGKey(program.config.seed), seeds)
        hp = jax.tree.map(lambda x: np.broadcast_to(x, (seeds,)), hp)
    else:
        keys = jax.random.PRNGKey(program.config.seed)
    n_sac = sac_updates_per_round(program.config)
    return program, runner, keys, hp, n_sac


def filled(fns: dict, state):
    """The state the pieces are timed on: two random-action rounds and one meta-NML epoch
    after init (buffers with data, a trained classifier)."""
    for _ in range(2):
        state, _ = fns["collect_random"](state)
    state, _ = fns["cnml_epoch"](state)
    return state


def row_names(n_sac: int, f_steps: int) -> dict[str, str]:
    """Table row → key of `Runner.pieces` and of `calls_per_round`, in the order timed."""
    return {"propose": "propose", "collect": "collect", "collect+eval": "collect_evaluate",
            f"sac x{n_sac}": "sac",
            f"f_phi x{f_steps}": "f_phi", "cnml epoch": "cnml_epoch", "evaluate": "evaluate"}


def bench(config: TrainConfig, seeds: int, repeats: int, profile_dir: str | None = None
          ) -> list[dict]:
    program, runner, keys, hp, n_sac = setup(config, seeds)
    cfg = program.config
    fns = runner.pieces(n_sac, cfg.f_steps)
    # Wait for the set-up: dispatch is asynchronous, so otherwise the first piece's compile +
    # first call time would include the set-up's meta-NML epoch.
    state = jax.block_until_ready(filled(fns, runner.init(keys, hp)))
    w = calls_per_round(cfg)
    rows = []
    for name, key in row_names(n_sac, cfg.f_steps).items():
        fn, per = fns[key], w[key]
        # The evaluation form not in use is timed too (weight 0): the two side by side are
        # what decides `eval_with_collect`.
        if per == 0.0 and key not in ("evaluate", "collect_evaluate"):
            continue
        print(f"  {name} ...", flush=True)  # a time-limited run shows where it stopped
        fn, compile_s = _compiled(fn, state)
        state, first, best = _timed(fn, state, repeats)
        if profile_dir:
            trace_dir = f"{profile_dir}/{seeds}_{name.split()[0]}"
            state = profile_trace.profile_step(fn, state, trace_dir)
        r = {"piece": name, "seeds": seeds, "compile_s": compile_s, "first_s": first,
             "call_ms": best * 1e3, "per_round": per, "round_ms": best * 1e3 * per}
        # printed at once: a run stopped by a time limit keeps the pieces it timed
        print(f"{r['piece']:<12} {r['seeds']:>5} {r['compile_s']:>9.2f} {r['first_s']:>8.2f} "
              f"{r['call_ms']:>10.2f} {r['per_round']:>9.3f} {r['round_ms']:>10.2f}", flush=True)
        rows.append(r)
    return rows


def compile_time(config: TrainConfig, seeds: int, threads: int, steps: int) -> dict:
    """`Runner.precompile` of every piece a run of `steps` env steps calls (its final
    evaluation included) on a fresh runner of `seeds` members with `threads` compile threads:
    the programs and the seconds (init's own compilation before the clock)."""
    program, runner, keys, hp, _ = setup(config, seeds)
    state = jax.block_until_ready(runner.init(keys, hp))
    n_rounds = -(-steps // (program.config.num_envs * program.T))
    n, seconds = compile_up_front(runner, state, program.config, range(n_rounds), threads,
                                  evaluate=True)
    return {"seeds": seeds, "threads": threads, "programs": n, "compile_s": seconds}


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    add_run_args(p, preset="paper")
    p.add_argument("--steps", type=int, default=500_000, help="env steps of the projected run")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--csv", default="build/bench_trainer.csv")
    p.add_argument("--profile", default=None, metavar="DIR", help="trace each piece into DIR")
    p.add_argument("--compile-threads", default=None, metavar="T1,T2",
                   help="instead: time Runner.precompile of the whole run's pieces with these "
                        "thread counts, a fresh runner each")
    args = p.parse_args(argv)
    if args.repeats < 1:
        p.error(f"--repeats {args.repeats} must be >= 1")
    config, seed_list = run_from_args(p, args)
    print(f"devices: {jax.devices()}  jax {jax.__version__}", flush=True)
    if args.compile_threads is not None:
        threads = int_list(p, "--compile-threads", args.compile_threads)
        if not threads or min(threads) < 1:
            p.error(f"--compile-threads {args.compile_threads!r}: thread counts must be >= 1")
        print(f"{'seeds':>5} {'threads':>7} {'programs':>8} {'compile_s':>9}")
        rows = []
        for s in seed_list:
            for t in threads:
                rows.append(compile_time(config, s, t, args.steps))
                r = rows[-1]
                print(f"{r['seeds']:>5} {r['threads']:>7} {r['programs']:>8} "
                      f"{r['compile_s']:>9.1f}", flush=True)
        return rows
    dev = f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}"
    head = (f"{'piece':<12} {'seeds':>5} {'compile_s':>9} {'first_s':>8} {'call_ms':>10} "
            f"{'per_round':>9} {'round_ms':>10}")
    rows = []
    per_round = config.num_envs * horizon(config)
    for s in seed_list:
        print(head)
        print("-" * len(head))
        got = bench(config, s, args.repeats, args.profile)
        round_s = sum(r["round_ms"] for r in got) / 1e3
        compile_s = sum(r["compile_s"] + r["first_s"] for r in got)
        run_s = round_s * args.steps / per_round
        print(f"seeds={s}: {round_s * 1e3:.1f} ms per round of {per_round} env steps → "
              f"{args.steps:,} env steps in {run_s:.0f} s (+ ≈{compile_s:.0f} s compile); "
              f"{s * per_round / round_s:,.0f} member env steps/s\n", flush=True)
        rows += [{**r, "device": dev, "env": config.env, "preset": config.preset,
                  "utd": config.utd} for r in got]
    write_csv(args.csv, rows)
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
