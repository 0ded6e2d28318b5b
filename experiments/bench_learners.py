"""Learner throughput: SAC updates/s and f_φ train steps/s, for 1 and for S vmapped seeds.

    python -m experiments.bench_learners                      # seeds 1,16; batch 512; 3×512
    python -m experiments.bench_learners --quick              # CPU smoke run (tiny sizes)
    python -m experiments.bench_learners --seeds 1,4,16 --steps 4000 --variants block,cond

Each program is one jit of a `lax.scan` over `--steps` updates on a fixed on-device batch per
seed (obs 10 = PointMaze 6 + ag 2 + goal 2, action 2), so the figures are the learner's cost
alone (no sampling, no env). S seeds = `jax.vmap` over S independent learner states (different
init keys and batches). Variants:
- block: `sac.update_block` (actor/target schedule unrolled statically; the trainer's path);
- cond:  `sac.update` (lax.cond on step % 2; under vmap the cond becomes a select that runs the
  actor branch on every call, so expect it slower for S > 1).
f_φ: `potential.train_step` (5 × 64-64 ensemble, batch `--f-batch`).
Reported: compile time (lower + compile) and the best of `--repeats` timed executions;
updates/s per seed = steps / seconds, aggregate = S · steps / seconds. `--profile DIR` traces
one more run of each program and prints where the device time goes. Bar on one H100:
SAC ≥ 2,000 updates/s for 1 seed and ≥ 8× that aggregate for 16 seeds.
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp

from experiments import profile_trace
from experiments.benchutil import int_list, write_csv
from outpace_jax import potential, sac

OBS, ACT, GOAL = 10, 2, 2


def _sac_batch(key, b):
    k = jax.random.split(key, 5)
    return sac.Transition(
        obs=jax.random.normal(k[0], (b, OBS)),
        action=jax.random.uniform(k[1], (b, ACT), minval=-1, maxval=1),
        reward=-jnp.ones((b,)),
        next_obs=jax.random.normal(k[3], (b, OBS)),
        done=(jax.random.uniform(k[4], (b,)) < 0.1).astype(jnp.float32),
    )


def sac_program(cfg: sac.SACConfig, seeds: int, batch: int, steps: int, variant: str,
                unroll: int):
    """-> (jitted run(states, batches, key) -> (states, loss sum), states, batches)."""
    period = cfg.period
    if variant == "block":
        n_iter = -(-steps // period)

        def one(state, b, key):
            bb = jax.tree.map(lambda x: jnp.broadcast_to(x, (period,) + x.shape), b)

            def body(s, k):
                s, m = sac.update_block(s, bb, k)
                return s, m["critic_loss"]

            state, losses = jax.lax.scan(body, state, jax.random.split(key, n_iter),
                                         unroll=unroll)
            return state, jnp.sum(losses)

        done_steps = n_iter * period
    elif variant == "cond":

        def one(state, b, key):
            def body(s, k):
                s, m = sac.update(s, b, k)
                return s, m["critic_loss"]

            state, losses = jax.lax.scan(body, state, jax.random.split(key, steps),
                                         unroll=unroll)
            return state, jnp.sum(losses)

        done_steps = steps
    else:
        raise ValueError(f"unknown SAC variant {variant!r}; expected 'block' or 'cond'")

    keys = jax.random.split(jax.random.key(0), seeds)
    states = jax.vmap(lambda k: sac.init(k, cfg, OBS, ACT, sac.SACHParams(adam_eps=1e-2)))(keys)
    batches = jax.vmap(lambda k: _sac_batch(k, batch))(jax.random.split(jax.random.key(1), seeds))
    run = jax.jit(lambda s, b, k: jax.vmap(one)(s, b, jax.random.split(k, seeds)),
                  donate_argnums=0)
    return run, states, batches, done_steps


def f_program(seeds: int, batch: int, steps: int, unroll: int):
    cfg = potential.PotentialConfig()
    keys = jax.random.split(jax.random.key(2), seeds)
    states = jax.vmap(lambda k: potential.init(k, cfg, GOAL))(keys)

    def mk(k):
        a, b, c = jax.random.split(k, 3)
        return potential.Batch(*(jax.random.normal(x, (batch, GOAL)) for x in (a, b, c)))

    batches = jax.vmap(mk)(jax.random.split(jax.random.key(3), seeds))

    def one(state, b, key):
        def body(s, k):
            s, m = potential.train_step(s, b, k)
            return s, m["loss"]

        state, losses = jax.lax.scan(body, state, jax.random.split(key, steps), unroll=unroll)
        return state, jnp.sum(losses)

    run = jax.jit(lambda s, b, k: jax.vmap(one)(s, b, jax.random.split(k, seeds)),
                  donate_argnums=0)
    return run, states, batches, steps


def time_program(run, states, batches, steps, repeats, profile_dir=None):
    t0 = time.perf_counter()
    compiled = run.lower(states, batches, jax.random.key(0)).compile()
    compile_s = time.perf_counter() - t0
    states, out = compiled(states, batches, jax.random.key(0))  # warm-up run
    jax.block_until_ready(out)
    best = float("inf")
    for r in range(repeats):
        t0 = time.perf_counter()
        states, out = compiled(states, batches, jax.random.key(r + 1))
        jax.block_until_ready((states, out))
        best = min(best, time.perf_counter() - t0)
    if not bool(jnp.all(jnp.isfinite(out))):
        raise RuntimeError("non-finite losses in the benchmark run")
    if profile_dir:
        key = jax.random.key(repeats + 1)
        profile_trace.profile_step(lambda s: compiled(s, batches, key), states, profile_dir)
    return compile_s, best


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--seeds", default="1,16", help="comma-separated vmapped seed counts")
    p.add_argument("--batch", type=int, default=512, help="SAC batch size")
    p.add_argument("--hidden", type=int, default=512, help="SAC hidden width")
    p.add_argument("--depth", type=int, default=3, help="SAC hidden layers")
    p.add_argument("--steps", type=int, default=2000, help="updates per timed run")
    p.add_argument("--f-batch", type=int, default=512, help="f_φ batch size")
    p.add_argument("--variants", default="block,cond", help="SAC variants: block, cond")
    p.add_argument("--unroll", type=int, default=1, help="lax.scan unroll factor")
    p.add_argument("--no-f", action="store_true", help="skip the f_φ benchmark")
    p.add_argument("--no-sac", action="store_true", help="skip the SAC benchmark")
    p.add_argument("--repeats", type=int, default=3, help="timed runs; the best counts")
    p.add_argument("--csv", default="build/bench_learners.csv", help="CSV output path")
    p.add_argument("--quick", action="store_true", help="tiny sizes for a CPU smoke run")
    p.add_argument("--dtype", default="float32", help="SAC compute dtypes, e.g. float32,bfloat16")
    p.add_argument("--profile", default=None, metavar="DIR", help="trace each program into DIR")
    args = p.parse_args(argv)
    seed_list = int_list(p, "--seeds", args.seeds)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    if any(v not in ("block", "cond") for v in variants):
        p.error(f"--variants {args.variants!r}: expected a subset of block,cond")
    if (not seed_list or min(seed_list) < 1 or min(args.batch, args.hidden, args.depth,
                                                   args.steps, args.repeats, args.unroll) < 1):
        p.error("seeds, batch, hidden, depth, steps, repeats and unroll must be >= 1")
    batch, hidden, steps, repeats, f_batch = (args.batch, args.hidden, args.steps, args.repeats,
                                              args.f_batch)
    if args.quick:
        seed_list = [min(s, 2) for s in seed_list]
        batch, hidden, steps, repeats, f_batch = min(batch, 64), min(hidden, 64), \
            min(steps, 20), 1, min(f_batch, 64)
    dtypes = [d.strip() for d in args.dtype.split(",") if d.strip()]
    cfgs = [sac.SACConfig(hidden=(hidden,) * args.depth, compute_dtype=d) for d in dtypes]
    cfg = cfgs[0]
    device = f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}"
    print(f"devices: {jax.devices()}  jax {jax.__version__}", flush=True)
    header = (f"{'learner':<8} {'variant':<10} {'seeds':>5} {'batch':>6} {'hidden':>10} "
              f"{'steps':>6} {'compile_s':>9} {'run_s':>8} {'upd/s/seed':>11} {'aggregate':>11}")
    print(header)
    print("-" * len(header))
    rows = []

    def record(learner, variant, s, b, hid, n, compile_s, run_s):
        row = {
            "learner": learner, "variant": variant, "seeds": s, "batch": b, "hidden": hid,
            "steps": n, "compile_s": round(compile_s, 2), "run_s": round(run_s, 4),
            "updates_per_s_per_seed": n / run_s, "aggregate_updates_per_s": s * n / run_s,
            "device": device,
        }
        rows.append(row)
        print(f"{learner:<8} {variant:<10} {s:>5} {b:>6} {hid:>10} {n:>6} {compile_s:>9.2f} "
              f"{run_s:>8.3f} {row['updates_per_s_per_seed']:>11,.1f} "
              f"{row['aggregate_updates_per_s']:>11,.1f}", flush=True)

    hid_s = "x".join(str(h) for h in cfg.hidden)
    for variant, c_sac in [] if args.no_sac else [(v, c) for c in cfgs for v in variants]:
        label = variant if c_sac.compute_dtype == "float32" else f"{variant}-bf16"
        for s in seed_list:
            run, st, bt, n = sac_program(c_sac, s, batch, steps, variant, args.unroll)
            prof = args.profile and f"{args.profile}/sac_{label}_{s}"
            c, t = time_program(run, st, bt, n, repeats, prof)
            record("sac", label, s, batch, hid_s, n, c, t)
    if not args.no_f:
        for s in seed_list:
            run, st, bt, n = f_program(s, f_batch, steps, args.unroll)
            prof = args.profile and f"{args.profile}/f_phi_{s}"
            c, t = time_program(run, st, bt, n, repeats, prof)
            record("f_phi", "step", s, f_batch, "5x(64x64)", n, c, t)

    sac_rows = [r for r in rows if r["learner"] == "sac"]
    for variant in sorted({r["variant"] for r in sac_rows}):
        one = [r for r in sac_rows if r["variant"] == variant and r["seeds"] == 1]
        many = [r for r in sac_rows if r["variant"] == variant and r["seeds"] == 16]
        if one and many and not args.quick:
            u1, u16 = one[0]["updates_per_s_per_seed"], many[0]["aggregate_updates_per_s"]
            print(f"bar [{variant}]: 1 seed {u1:,.0f}/s (>= 2,000: {u1 >= 2000}); "
                  f"16 seeds aggregate {u16:,.0f}/s = {u16 / u1:.1f}x (>= 8x: {u16 >= 8 * u1})")
    write_csv(args.csv, rows)
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
