"""Benchmark meta-NML: ``predict`` (naive vmap vs low-rank fast, every pool mode and matmul
precision), one meta-train epoch, and a PyTorch baseline of the same math in the same process.

    python experiments/bench_cnml.py                      # GPU: Q ∈ {2600, 10000, 100000}, H 2048
    python experiments/bench_cnml.py --quick              # CPU smoke run, tiny sizes
    python experiments/bench_cnml.py --csv build/bench_cnml.csv
    # split into parts of a few minutes each:
    python experiments/bench_cnml.py --queries 2600 --no-train --csv build/bench_cnml_2600.csv
    python experiments/bench_cnml.py --queries 10000,100000 --no-train --no-torch
    python experiments/bench_cnml.py --no-predict --csv build/bench_cnml_train.csv

Every implementation gets the same parameters, pool, queries and per-query context indices, so
outputs are compared elementwise: ``diff_ref`` is max |p − p_ref| against the naive JAX path at
``highest`` (true float32) matmul precision, ``diff_torch`` against the PyTorch float32 loop
(TF32 off) or, past its size limit, the PyTorch ``torch.func.vmap`` version.

The PyTorch rows are optional (skipped with a message when ``import torch`` fails):
``torch-loop`` is the reference's shape — a Python loop over queries, per label autograd of the
weighted inner loss, an SGD step, a forward at the query — and ``torch-vmap`` is the same
function under ``torch.func.vmap(grad(...))``, chunked.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

# JAX and PyTorch share the card in this process: don't let JAX grab 75% of it up front.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from experiments.benchutil import write_csv  # noqa: E402
from outpace_jax import cnml  # noqa: E402

PRECISIONS = ("highest", "TF32_TF32_F32_X3", "BF16_BF16_F32_X6", "default", "BF16_BF16_F32")


def _time(fn, repeats: int) -> tuple[float, object]:
    """Median wall seconds of fn() over repeats (after one warm-up call), and its last output."""
    out = jax.block_until_ready(fn())
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), out


# --------------------------------------------------------------------------------------------
# PyTorch baseline (same math; imported lazily)


def torch_predict(params, q, cx, cy, idx, cfg: cnml.CNMLConfig, mode: str, chunk: int = 128,
                  device: str | None = None):
    """p [Q] (numpy) with PyTorch float32 (TF32 off). idx [Q, 2, n_context]: each query's
    context indices for label 0 and for label 1. mode: 'loop' or 'vmap'."""
    import torch
    from torch.func import grad, vmap

    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    dev = device or ("cuda" if torch.cuda.is_available() else "cpu")
    ps = [(torch.tensor(np.array(w), device=dev), torch.tensor(np.array(b), device=dev))
          for w, b in params]
    s = cfg.input_scale
    tq = torch.tensor(np.asarray(q) * s, dtype=torch.float32, device=dev)
    tcx = torch.tensor(np.asarray(cx) * s, dtype=torch.float32, device=dev)
    tcy = torch.tensor(np.asarray(cy), dtype=torch.float32, device=dev)
    tidx = torch.tensor(np.asarray(idx), dtype=torch.long, device=dev)
    qw = torch.full((1,), cfg.query_weight, device=dev)
    lr, ds = cfg.inner_lr, cfg.dist_scale

    def fwd(p, x):
        h = x
        for i, (w, b) in enumerate(p):
            h = h @ w + b
            if i < len(p) - 1:
                h = torch.relu(h)
        return h

    def loss(p, x, y1, wts):  # y1: float labels in {0, 1}
        logp = torch.log_softmax(fwd(p, x), -1)
        ce = -(logp[:, 0] * (1 - y1) + logp[:, 1] * y1)
        return (wts * ce).sum() / wts.sum()

    def one(p, qi, xc, yc, label):  # → log p_label of the adapted net at qi
        x = torch.cat([qi[None], xc])
        y1 = torch.cat([label[None], yc])
        wts = torch.cat([qw, torch.exp(-ds * torch.linalg.norm(xc - qi[None], dim=1))])
        g = grad(loss)(p, x, y1, wts)
        new = [(w - lr * gw, b - lr * gb) for (w, b), (gw, gb) in zip(p, g, strict=True)]
        logp = torch.log_softmax(fwd(new, qi[None]), -1)[0]
        return logp[0] * (1 - label) + logp[1] * label

    out = []
    with torch.no_grad():
        if mode == "loop":
            flat = [t for wb in ps for t in wb]
            for i in range(tq.shape[0]):
                qi = tq[i]
                lps = []
                for c in (0.0, 1.0):  # each label its own context set: idx [Q, 2, n_context]
                    xc, yc = tcx[tidx[i, int(c)]], tcy[tidx[i, int(c)]]
                    label = torch.tensor(c, device=dev)
                    with torch.enable_grad():
                        leaves = [t.detach().requires_grad_() for t in flat]
                        p = [(leaves[2 * j], leaves[2 * j + 1]) for j in range(len(ps))]
                        x = torch.cat([qi[None], xc])
                        y1 = torch.cat([label[None], yc])
                        wts = torch.cat([qw, torch.exp(-ds * torch.linalg.norm(xc - qi[None],
                                                                              dim=1))])
                        gs = torch.autograd.grad(loss(p, x, y1, wts), leaves)
                    new = [(flat[2 * j] - lr * gs[2 * j], flat[2 * j + 1] - lr * gs[2 * j + 1])
                           for j in range(len(ps))]
                    lp = torch.log_softmax(fwd(new, qi[None]), -1)[0]
                    lps.append(lp[int(c)])
                out.append(torch.sigmoid(lps[1] - lps[0]))
            res = torch.stack(out)
        else:
            labels = torch.tensor([0.0, 1.0], device=dev)
            # inner vmap over the two labels, each with its own context set
            f = vmap(vmap(one, in_dims=(None, None, 0, 0, 0)),
                     in_dims=(None, 0, 0, 0, None))
            for i in range(0, tq.shape[0], chunk):
                sl = slice(i, i + chunk)
                lp = f(ps, tq[sl], tcx[tidx[sl]], tcy[tidx[sl]], labels)  # [C, 2]
                out.append(torch.sigmoid(lp[:, 1] - lp[:, 0]))
            res = torch.cat(out)
        if dev == "cuda":
            torch.cuda.synchronize()
    res = res.cpu().numpy()
    if dev == "cuda":
        del ps, tq, tcx, tcy, tidx
        torch.cuda.empty_cache()
    return res


def _torch_time(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


# --------------------------------------------------------------------------------------------


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--queries", default="2600,10000,100000")
    ap.add_argument("--hidden", type=int, default=2048)
    ap.add_argument("--pool", type=int, default=2048, help="finetune pool size M")
    ap.add_argument("--precisions", default=",".join(PRECISIONS))
    ap.add_argument("--impls", default="naive,fast-dense,fast-gather,fast-fused")
    ap.add_argument("--naive-chunk", type=int, default=64)
    ap.add_argument("--fast-chunk", type=int, default=4096)
    ap.add_argument("--naive-max-q", type=int, default=10_000)
    ap.add_argument("--torch-loop-max-q", type=int, default=2600)
    ap.add_argument("--torch-vmap-max-q", type=int, default=10_000)
    ap.add_argument("--torch-chunk", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-torch", action="store_true")
    ap.add_argument("--no-train", action="store_true", help="skip the meta-train epoch rows")
    ap.add_argument("--no-predict", action="store_true", help="only the meta-train epoch rows")
    ap.add_argument("--csv", default=None)
    ap.add_argument("--quick", action="store_true", help="tiny sizes for a CPU smoke run")
    args = ap.parse_args(argv)

    if args.quick:  # tiny sizes, except where a flag was given explicitly
        for name, val in (("hidden", 64), ("pool", 128), ("repeats", 2), ("queries", "260,1000"),
                          ("precisions", "highest,default"), ("naive_chunk", 32),
                          ("fast_chunk", 512), ("torch_loop_max_q", 260),
                          ("torch_vmap_max_q", 1000)):
            if getattr(args, name) == ap.get_default(name):
                setattr(args, name, val)
        n_outer, n_points = 63, 64
    else:
        n_outer, n_points = 1023, 512
    qs = [] if args.no_predict else [int(x) for x in args.queries.split(",")]
    precisions = args.precisions.split(",")
    impls = args.impls.split(",")
    dim = 2
    device = f"{jax.default_backend()}:{jax.devices()[0].device_kind}"
    print(f"device {device}  hidden {args.hidden}  pool {args.pool}  jax {jax.__version__}")

    have_torch = False
    if not args.no_torch:
        try:
            import torch

            have_torch = True
            print(f"torch {torch.__version__} cuda={torch.cuda.is_available()}")
        except ImportError as e:
            print(f"PyTorch baseline skipped: {e}")

    base = cnml.CNMLConfig(hidden=(args.hidden, args.hidden), chunk_size=args.naive_chunk,
                           fast_chunk_size=args.fast_chunk, n_outer=n_outer)
    rng = np.random.default_rng(0)
    params = cnml.init_params(jax.random.PRNGKey(0), base, dim)
    # Meta-trained nets are sharper than fresh init; scale so the adaptation is not negligible.
    params = [(w * 1.5, b) for w, b in params]
    half = args.pool // 2
    cx = np.concatenate([rng.normal(size=(half, dim)) * 0.3 + 2.0,
                         rng.normal(size=(args.pool - half, dim)) * 0.3 - 2.0]).astype(np.float32)
    cy = np.concatenate([np.ones(half), np.zeros(args.pool - half)]).astype(np.int32)
    cxj, cyj = jnp.asarray(cx), jnp.asarray(cy)

    rows = []

    def record(kind, impl, prec, q, t, diff_ref=np.nan, diff_torch=np.nan, note=""):
        row = dict(kind=kind, impl=impl, precision=prec, Q=q, hidden=args.hidden,
                   time_ms=t * 1e3, per_s=(q / t if t > 0 else np.nan),
                   diff_ref=diff_ref, diff_torch=diff_torch, device=device, note=note)
        rows.append(row)
        print(f"{kind:10s} {impl:12s} {prec:17s} Q={q:>7d}  {t * 1e3:10.2f} ms  "
              f"{row['per_s']:12.0f}/s  diff_ref={diff_ref:.2e}  diff_torch={diff_torch:.2e}"
              f"  {note}", flush=True)

    for nq in qs:
        q = (rng.uniform(-4.0, 4.0, size=(nq, dim))).astype(np.float32)
        qj = jnp.asarray(q)
        idx = cnml.sample_context_indices(jax.random.PRNGKey(nq), nq, args.pool, base.n_context)
        ref, ref_note, p_torch = None, "", None

        def run_jax(impl, prec):
            name, _, pool = impl.partition("-")
            cfg = dataclasses.replace(base, impl=name, pool_mode=pool or "dense", precision=prec)
            fn = jax.jit(lambda qj, idx, cfg=cfg: cnml.predict(params, qj, (cxj, cyj), None, cfg,
                                                               context_idx=idx))
            reps = args.repeats if nq <= 10_000 else min(args.repeats, 3)
            try:
                t, p = _time(lambda: fn(qj, idx), reps)
            except Exception as e:  # unsupported precision / out of memory
                print(f"{impl} {prec} Q={nq}: failed: {type(e).__name__}: "
                      f"{str(e).splitlines()[0][:160]}")
                return None
            return t, np.asarray(p)

        # The float32 reference first, so every later row can be compared against it.
        jax_impls = [(i, pr) for pr in precisions for i in impls
                     if not (i == "naive" and nq > args.naive_max_q)]
        first = ("naive", "highest") if ("naive", "highest") in jax_impls else None
        if first is None and ("fast-dense", "highest") in jax_impls:
            first = ("fast-dense", "highest")
        done = {}
        if first is not None:
            res = run_jax(*first)
            if res is not None:
                done[first] = res
                ref, ref_note = res[1], f"ref={first[0]}@highest"
        if have_torch:
            for mode, lim in (("loop", args.torch_loop_max_q), ("vmap", args.torch_vmap_max_q)):
                if nq > lim:
                    print(f"torch-{mode} skipped for Q={nq} (> {lim})")
                    continue
                # Warm-up (CUDA context, kernels) on a few queries.
                torch_predict(params, q[:4], cx, cy, np.asarray(idx[:4]), base, mode,
                              args.torch_chunk)
                t, p = _torch_time(lambda mode=mode: torch_predict(
                    params, q, cx, cy, np.asarray(idx), base, mode, args.torch_chunk))
                if p_torch is None:
                    p_torch = p
                dr = float(np.max(np.abs(p - ref))) if ref is not None else np.nan
                record("predict", f"torch-{mode}", "float32", nq, t, dr,
                       float(np.max(np.abs(p - p_torch))), ref_note)
        for key in jax_impls:
            res = done.get(key) or run_jax(*key)
            if res is None:
                continue
            t, p = res
            dr = float(np.max(np.abs(p - ref))) if ref is not None else np.nan
            dt = float(np.max(np.abs(p - p_torch))) if p_torch is not None else np.nan
            record("predict", key[0], key[1], nq, t, dr, dt, ref_note)

    if not args.no_train:
        data = cnml.MetaNMLData(jnp.asarray(cx[:half]), jnp.asarray(cx[half:]))
        n_tasks = 2 * n_points
        # The trainer's precision (default) first: a time-limited run still reports it.
        for prec in ("default", "BF16_BF16_F32", "TF32_TF32_F32_X3", "highest"):
            if prec not in precisions:
                continue
            for so in (True, False):
                cfg = dataclasses.replace(base, precision=prec, second_order=so)
                state = cnml.init(jax.random.PRNGKey(1), cfg, dim)
                ep = jax.jit(lambda s, k, cfg=cfg: cnml.meta_train_epoch(s, data, k, cfg,
                                                                         n_points=n_points))
                try:
                    t, _ = _time(lambda ep=ep, state=state: ep(state, jax.random.PRNGKey(2)),
                                 max(1, args.repeats // 2))
                except Exception as e:
                    print(f"meta-train {prec}: failed: {type(e).__name__}: "
                          f"{str(e).splitlines()[0][:160]}")
                    continue
                record("meta_epoch", "2nd-order" if so else "1st-order", prec, n_tasks, t,
                       note=f"{n_tasks} tasks, outer {2 * n_outer + 1} pts")

    print("\nratios (same Q, same card):")
    by = {(r["kind"], r["impl"], r["precision"], r["Q"]): r["time_ms"] for r in rows}
    for nq in qs:
        base_keys = [k for k in by if k[0] == "predict" and k[3] == nq]
        for b in ("torch-loop", "torch-vmap", "naive"):
            bk = [k for k in base_keys if k[1] == b and k[2] in ("float32", "highest")]
            if not bk:
                continue
            bt = by[bk[0]]
            for k in base_keys:
                if k[1].startswith("fast"):
                    print(f"  Q={nq:>7d}  {b:10s} / {k[1]:12s} [{k[2]}] = {bt / by[k]:8.1f}x")
    write_csv(args.csv, rows)


if __name__ == "__main__":
    main()
