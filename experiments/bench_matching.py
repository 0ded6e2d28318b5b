"""Benchmark `outpace_jax.matching`: time and optimality gap per method and size.

    python -m experiments.bench_matching [--sizes 20x100,200x2000,1024x8192] [--vmap 32]
        [--csv PATH] [--quick] [--repeats 20] [--methods auction,sinkhorn,hungarian,scipy]
        [--cpu-too] [--opts '{"auction": {"sparse": 0, "unroll": 4}}'] [--profile DIR]

Every jitted call is warmed up first (compile excluded) and timed with block_until_ready;
the median of --repeats runs is reported. gap/range = (cost - scipy optimum) / cost range,
both in float64 on the host. scipy is timed on the host (float64 linear_sum_assignment,
outside JAX). Rows: each method on uniform costs; the auction on the degenerate family
(goal-independent rows, the reference OUTPACE cost) and vmapped over --vmap problems.
--profile DIR traces one more call of each jitted method on uniform costs and prints where the
device time goes (`experiments/profile_trace.py`).
Bars (one H100): auction exact within 1e-4 of range at 200x2000 <= 3 ms, 1024x8192 <= 30 ms;
degenerate <= 1 ms; vmap over 32 <= 2x one problem.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import jax
import numpy as np
from scipy.optimize import linear_sum_assignment

from experiments import profile_trace
from experiments.benchutil import write_csv
from outpace_jax import matching as M

HUNGARIAN_MAX_WORK = 2e9  # K^2 N above which the O(K^2 N) sequential Hungarian is skipped


def make(family: str, k: int, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if family == "uniform":
        c = rng.random((k, n))
    elif family == "degenerate":
        c = rng.random((k, 1)) + rng.random((1, n))
    else:
        raise ValueError(family)
    return np.asarray(c, np.float32)


def opt_value(c: np.ndarray) -> float:
    c64 = c.astype(np.float64)
    r, j = linear_sum_assignment(c64)
    return float(c64[r, j].sum())


def timed(fn, *args, repeats: int) -> tuple[float, object]:
    out = jax.block_until_ready(fn(*args))  # compile + warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times), out


def gap_of(c: np.ndarray, cols, opt: float) -> float:
    cols = np.asarray(cols)
    val = float(c.astype(np.float64)[np.arange(c.shape[0]), cols].sum())
    return (val - opt) / max(float(np.ptp(c)), 1e-30)


def bench(device, sizes, methods, vmap_n, repeats, rows, opts, profile_dir=None):
    dname = f"{device.platform}:{device.device_kind}"
    for k, n in sizes:
        for family in ("uniform", "degenerate"):
            c = make(family, k, n, seed=0)
            opt = opt_value(c)
            cd = jax.device_put(c, device)
            fam_methods = methods if family == "uniform" else [m for m in methods
                                                              if m in ("auction", "scipy")]
            for method in fam_methods:
                if method == "scipy":
                    t_ms = 1e3 * statistics.median(
                        _host_time(c) for _ in range(max(1, min(repeats, 5))))
                    rows.append(dict(device="host", method="scipy", family=family, K=k, N=n,
                                     batch=1, time_ms=t_ms, gap_over_range=0.0,
                                     bound_over_range=0.0, converged=True, rounds=""))
                    continue
                if method == "hungarian" and k * k * n > HUNGARIAN_MAX_WORK:
                    continue
                fn = jax.jit(lambda x, m=method: M.assign(x, m, **opts.get(m, {})))
                t_ms, out = timed(fn, cd, repeats=repeats)
                if profile_dir and family == "uniform":
                    profile_trace.profile(lambda f=fn: f(cd), f"{profile_dir}/{method}_{k}x{n}")
                rng_c = max(float(np.ptp(c)), 1e-30)
                rounds = out.info.get("rounds", out.info.get("auction_rounds", ""))
                rows.append(dict(device=dname, method=method, family=family, K=k, N=n,
                                 batch=1, time_ms=t_ms, gap_over_range=gap_of(c, out.cols, opt),
                                 bound_over_range=float(out.gap_bound) / rng_c,
                                 converged=bool(out.converged),
                                 rounds=int(rounds) if rounds != "" else ""))
        if vmap_n and "auction" in methods:
            cb = np.stack([make("uniform", k, n, seed=s) for s in range(vmap_n)])
            fn = jax.jit(jax.vmap(lambda x: M.assign(x, "auction", **opts.get("auction", {}))))
            t_ms, out = timed(fn, jax.device_put(cb, device), repeats=repeats)
            gaps = [gap_of(cb[b], out.cols[b], opt_value(cb[b])) for b in range(vmap_n)]
            bounds = np.asarray(out.gap_bound) / np.ptp(cb, axis=(1, 2))
            rows.append(dict(device=dname, method="auction-vmap", family="uniform", K=k, N=n,
                             batch=vmap_n, time_ms=t_ms, gap_over_range=max(gaps),
                             bound_over_range=float(bounds.max()),
                             converged=bool(np.all(out.converged)),
                             rounds=int(np.max(out.info["rounds"]))))


def _host_time(c: np.ndarray) -> float:
    c64 = c.astype(np.float64)
    t0 = time.perf_counter()
    linear_sum_assignment(c64)
    return time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="20x100,200x2000,1024x8192")
    ap.add_argument("--vmap", type=int, default=32, help="batch for the vmap row (0: none)")
    ap.add_argument("--csv", default=None)
    ap.add_argument("--quick", action="store_true", help="tiny sizes, CPU smoke run")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--methods", default="auction,sinkhorn,hungarian,scipy")
    ap.add_argument("--opts", default="{}",
                    help='per-method options as JSON, e.g. \'{"auction": {"sparse": 0}}\'')
    ap.add_argument("--profile", default=None, metavar="DIR",
                    help="trace one call of each method into DIR")
    ap.add_argument("--cpu-too", action="store_true",
                    help="also time on the CPU backend when the default is an accelerator")
    args = ap.parse_args(argv)
    if args.quick:
        args.sizes, args.vmap, args.repeats = "20x100,64x256", min(args.vmap, 4), 3
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    methods = args.methods.split(",")
    devices = [jax.devices()[0]]
    if args.cpu_too and devices[0].platform != "cpu":
        devices.append(jax.devices("cpu")[0])
    hdr = (f"{'device':<18} {'method':<13} {'family':<10} {'KxN':>10} {'batch':>5} "
           f"{'time_ms':>10} {'gap/range':>10} {'bound/rng':>10} {'conv':>5} {'rounds':>6}")
    print(hdr)
    print("-" * len(hdr))
    rows: list[dict] = []
    # Rows are printed (and the CSV rewritten) after every size, so a run cut off by a time
    # limit still reports what it measured.
    for dev in devices:
        for size in sizes:
            first = len(rows)
            bench(dev, [size], methods, args.vmap, args.repeats, rows, json.loads(args.opts),
                  args.profile)
            singles = {(r["device"], r["K"], r["N"]): r["time_ms"] for r in rows
                       if r["method"] == "auction" and r["family"] == "uniform"}
            for r in rows[first:]:
                extra = ""
                if r["method"] == "auction-vmap":
                    one = singles.get((r["device"], r["K"], r["N"]))
                    if one:
                        extra = f"  ({r['time_ms'] / one:.2f}x one problem)"
                print(f"{r['device'][:18]:<18} {r['method']:<13} {r['family']:<10} "
                      f"{str(r['K']) + 'x' + str(r['N']):>10} {r['batch']:>5} "
                      f"{r['time_ms']:>10.3f} {r['gap_over_range']:>10.2e} "
                      f"{r['bound_over_range']:>10.2e} {str(r['converged']):>5} "
                      f"{str(r['rounds']):>6}{extra}", flush=True)
            write_csv(args.csv, rows)
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
