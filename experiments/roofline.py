"""Floating-point operations of a training round, piece by piece, with every loop's trip count in.

    python -m experiments.roofline                             # PointUMaze official, seeds 1,16
    python -m experiments.roofline --seeds 1 --set sac_hidden=(64,64)
    python -m experiments.roofline --times build/bench_trainer.csv   # + achieved TFLOP/s
    python -m experiments.roofline --seeds 1 --measure-trips --loops  # run-time loop counts

For each seed count S the script builds the trainer's `Runner` as experiments/bench_trainer.py
does (vmapped over S members when S > 1) and counts the FLOPs of one call of every piece of a
round — propose, collect, `sac_updates(n)` with n = utd·E·T, one f_φ block, one meta-NML epoch,
evaluation — then weights them by the calls per round of the reference schedule
(`bench_trainer.calls_per_round`). With `--times` it reads the CSV that bench_trainer writes and
prints the achieved TFLOP/s of every piece and of the round, and their fraction of a peak.

Why not XLA's `compiled.cost_analysis()`: it counts a `while` body (every `lax.scan` becomes
one) once whatever its trip count, and both branches of a conditional. The SAC piece's body is
one actor/target period of `sac.update_block` (2 critic updates, 1 actor update), so its
analysis reads the same ≈13.7 GFLOP for 2 updates or for 100; the meta-NML epoch's 64 meta-steps
read as one, the rollout's T env steps as one.

How the count is made instead: every piece is traced — not compiled and not run: the state is
`jax.eval_shape` of `Runner.init` — to its jaxpr, and the jaxpr is walked with an absolute
multiplier m, the number of times an equation runs per call of the piece:

- `scan`: its body at m · length; the length is static, so this is exact;
- call-like equations (jit, custom_jvp / custom_vjp calls, checkpoint): the callee at m;
- `cond` (a scalar predicate; a batched one is already a `select` in the jaxpr after `vmap`, and
  both of its sides run, which the walk then counts as such): the costlier branch at m, an upper
  bound, or with `--measure-trips` each branch at the number of times it ran;
- `while` (in this trainer always data-dependent: a `fori_loop` with static bounds is traced as
  a `scan`): body and condition at `--while-trips` (default 1) trips per execution, marked "*",
  or with `--measure-trips` at the trips counted while the piece ran (below). One trip is the
  most that `batching.cond_any` takes and the least that a solver does. A loop batched by
  `vmap` runs while any member's predicate holds and evaluates the predicate once more per trip
  to keep finished members' carries (the while primitive's lowering); both are counted;
- leaves: `dot_general` 2·|out|·K (K the contracted size) and convolutions alike, as "matmul"
  FLOPs (what the tensor cores run); elementwise arithmetic, comparisons and selects on floats
  1 FLOP per output element (transcendentals included), reductions and scatter-adds 1 per input
  element, Cholesky n³/3 and triangular solves m²n, as "other" FLOPs; data movement (gather,
  slices, reshapes, sorts, top-k, random bits, casts) and integer work 0.

Conditionals on the schedule need no special case: `sac.update_block` unrolls the actor/target
period statically, so the jaxpr of one scan trip holds exactly what the schedule runs (critic +
actor + α + soft target, then critic alone) and the actor's every-2nd update is counted as it
happens. The data-dependent loops are the MJX constraint solver of every env step (iterations
until converged), `batching.cond_any`'s post-success goal switch in the rollout (0 or 1 trip a
step) and the matchers' iterations in `propose`. `--measure-trips` gets their counts: it builds
and fills a state as bench_trainer does (two random-action rounds, one meta-NML epoch), then runs
each piece once, in bench_trainer's order and on the state the one before left, through an
interpreter of its jaxpr that rebuilds every `while` and `cond` with a counter threaded through
the enclosing loops; the counts are those of the program as it runs (under `vmap`, a batched
loop's trips while any member runs) on the early-training state that bench_trainer times, when
few rollouts reach their goals and switch.

Matmul FLOPs are the same at any precision. `%peak` divides all FLOPs by `--peak-tflops`, a
tensor-core figure; `matmul%` says how much of a piece is tensor-core work.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import os
import sys
from collections.abc import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
from jax.extend import core as jcore

from experiments.bench_trainer import (
    add_run_args,
    calls_per_round,
    filled,
    row_names,
    run_from_args,
    setup,
)
from outpace_jax.config import TrainConfig
from outpace_jax.trainer import horizon

__all__ = ["Flops", "Loop", "Count", "count_jaxpr", "count_fn", "measure_trips",
           "piece_counts", "main"]

# Where a loop's own count comes from.
STATIC, ASSUMED, MEASURED, MAX_BRANCH = "static", "assumed", "measured", "max branch"

# No floating-point arithmetic: data movement, layout, casts, random bits, sorting.
_FREE = frozenset({
    "broadcast_in_dim", "reshape", "squeeze", "expand_dims", "transpose", "rev", "slice",
    "dynamic_slice", "dynamic_update_slice", "gather", "scatter", "concatenate", "pad", "split",
    "stack", "tile", "iota", "copy", "copy_p", "convert_element_type", "bitcast_convert_type",
    "stop_gradient", "sort", "top_k", "random_bits", "random_split", "random_fold_in",
    "random_seed", "random_wrap", "random_unwrap", "threefry2x32", "rng_bit_generator",
    "device_put", "optimization_barrier", "zeros_like", "full_like", "empty", "unstack",
})
# One FLOP per output element (when an operand or the result is floating-point).
_ELEMENTWISE = frozenset({
    "add", "add_any", "sub", "mul", "div", "rem", "pow", "integer_pow", "max", "min", "neg",
    "sign", "abs", "floor", "ceil", "round", "nextafter", "copysign", "exp", "exp2", "log",
    "log1p", "expm1", "tanh", "logistic", "sin", "cos", "tan", "asin", "acos", "atan", "atan2",
    "sinh", "cosh", "asinh", "acosh", "atanh", "sqrt", "rsqrt", "cbrt", "square", "erf", "erfc",
    "erf_inv", "lgamma", "digamma", "igamma", "igammac", "is_finite", "eq", "ne", "lt", "le",
    "gt", "ge", "select_n", "clamp", "reduce_precision", "real", "imag", "conj", "complex",
    "not", "and", "or", "xor", "one_minus_square",
})
# One FLOP per input element.
_REDUCTIONS = frozenset({
    "reduce_sum", "reduce_max", "reduce_min", "reduce_prod", "reduce_and", "reduce_or",
    "argmax", "argmin", "cumsum", "cumprod", "cummax", "cummin", "cumlogsumexp",
})
_SCATTER_ARITH = frozenset({"scatter-add", "scatter_add", "scatter-mul", "scatter_mul",
                            "scatter-min", "scatter_min", "scatter-max", "scatter_max"})


@dataclasses.dataclass(frozen=True)
class Flops:
    """FLOPs split into matmul (dot_general, convolution) and other (elementwise, reductions)."""

    matmul: float = 0.0
    other: float = 0.0

    @property
    def total(self) -> float:
        return self.matmul + self.other

    def __add__(self, o: Flops) -> Flops:
        return Flops(self.matmul + o.matmul, self.other + o.other)

    def __mul__(self, k: float) -> Flops:
        return Flops(self.matmul * k, self.other * k)


@dataclasses.dataclass(frozen=True)
class Loop:
    """One loop or conditional of a piece, per call of the piece.

    key: its path in the jaxpr tree (equation indices and sub-jaxpr names); kind: "scan",
    "while" or "cond"; where: the source line that built it; depth: nesting depth; runs: how many
    times the equation runs; trips: how many times its body runs (runs · length for a scan; a
    cond's branches run `runs` times in all); flops: everything under it; how: STATIC (a scan),
    ASSUMED (a while at `while_trips` per run), MEASURED, or MAX_BRANCH (a cond, unmeasured)."""

    key: tuple
    kind: str
    where: str
    depth: int
    runs: float
    trips: float
    flops: Flops
    how: str

    @property
    def per_run(self) -> float:
        """Trips per execution of the loop (a scan's length)."""
        return self.trips / self.runs if self.runs else 0.0


@dataclasses.dataclass(frozen=True)
class Count:
    """FLOPs of one call of a jaxpr, its loops (in walk order, outer before inner) and the
    primitives it counted as elementwise without knowing them."""

    flops: Flops
    loops: tuple[Loop, ...]
    unknown: frozenset[str]

    @property
    def data_dependent(self) -> tuple[Loop, ...]:
        return tuple(lp for lp in self.loops if lp.how in (ASSUMED, MAX_BRANCH, MEASURED))

    @property
    def assumed(self) -> bool:
        return any(lp.how in (ASSUMED, MAX_BRANCH) for lp in self.loops)


# ---- the walk ---------------------------------------------------------------------------------


def _size(aval) -> int:
    return int(math.prod(getattr(aval, "shape", ())))


def _floating(aval) -> bool:
    dtype = getattr(aval, "dtype", None)
    return dtype is not None and jnp.issubdtype(dtype, jnp.inexact)


def _sub_jaxprs(params: Mapping) -> list[tuple[jcore.Jaxpr, Sequence]]:
    """(jaxpr, consts) of the jaxprs among an equation's params (a callee, a custom rule's
    primal body …); consts are empty for an open jaxpr."""
    out = []
    for v in params.values():
        for s in (v if isinstance(v, (tuple, list)) else (v,)):
            if isinstance(s, jcore.ClosedJaxpr):
                out.append((s.jaxpr, s.consts))
            elif isinstance(s, jcore.Jaxpr):
                out.append((s, []))
    return out


def _where(eqn: jcore.JaxprEqn) -> str:
    """'file:line (function)' of the user frame that built eqn, shortened; '?' if unknown."""
    try:
        from jax._src import source_info_util

        text = source_info_util.summarize(eqn.source_info)
    except Exception:  # a private helper: the count does not depend on it
        return "?"
    for marker in ("site-packages" + os.sep, os.getcwd() + os.sep):
        i = text.find(marker)
        if i >= 0:
            return text[i + len(marker):]
    return text


def _leaf(eqn: jcore.JaxprEqn, unknown: set[str]) -> Flops:
    """FLOPs of one run of a primitive without sub-jaxprs (conventions: module docstring)."""
    name = eqn.primitive.name
    ins = [v.aval for v in eqn.invars]
    outs = [v.aval for v in eqn.outvars]
    if name == "dot_general":
        (lhs_contract, _), _ = eqn.params["dimension_numbers"]
        k = math.prod(ins[0].shape[d] for d in lhs_contract)
        return Flops(matmul=2.0 * _size(outs[0]) * k)
    if name == "conv_general_dilated":
        rhs = ins[1]
        out_feature_dim = eqn.params["dimension_numbers"].rhs_spec[0]
        per_output = _size(rhs) / rhs.shape[out_feature_dim]  # in-features/group × window
        return Flops(matmul=2.0 * _size(outs[0]) * per_output)
    if not any(_floating(a) for a in ins + outs) or name in _FREE:
        return Flops()
    if name in _REDUCTIONS:
        return Flops(other=float(_size(ins[0])))
    if name in _SCATTER_ARITH:
        return Flops(other=float(_size(ins[2])))  # operand, indices, updates
    if name == "cholesky":
        n = ins[0].shape[-1]
        return Flops(other=_size(ins[0]) / (n * n) * n ** 3 / 3.0)
    if name == "triangular_solve":
        a, b = ins[0], ins[1]
        m = a.shape[-1]
        return Flops(other=_size(b) * m)
    if name not in _ELEMENTWISE:
        unknown.add(name)
    return Flops(other=float(max((_size(a) for a in outs), default=0)))


class _Walker:
    """The walk of the module docstring; `loops` and `unknown` collect what it met."""

    def __init__(self, measured: Mapping[tuple, float] | None, while_trips: float):
        self.measured = measured
        self.while_trips = while_trips
        self.loops: list[Loop] = []
        self.unknown: set[str] = set()

    def jaxpr(self, jaxpr: jcore.Jaxpr, m: float, key: tuple, depth: int) -> Flops:
        total = Flops()
        for i, eqn in enumerate(jaxpr.eqns):
            total = total + self.eqn(eqn, m, key + (i,), depth)
        return total

    def _record(self, key: tuple, kind: str, eqn: jcore.JaxprEqn, depth: int, runs: float,
                trips: float, flops: Flops, how: str, at: int | None = None) -> None:
        loop = Loop(key, kind, _where(eqn), depth, runs, trips, flops, how)
        if at is None:
            self.loops.append(loop)
        else:  # before the loops nested in it, so the list reads outer → inner
            self.loops.insert(at, loop)

    def eqn(self, eqn: jcore.JaxprEqn, m: float, key: tuple, depth: int) -> Flops:
        name, p = eqn.primitive.name, eqn.params
        at = len(self.loops)
        if name == "scan":
            trips = m * p["length"]
            f = self.jaxpr(p["jaxpr"].jaxpr, trips, key + ("jaxpr",), depth + 1)
            self._record(key, "scan", eqn, depth, m, trips, f, STATIC, at)
            return f
        if name == "while":
            if self.measured is not None:
                trips, how = float(self.measured[key]), MEASURED
            else:
                trips, how = m * self.while_trips, ASSUMED
            cj = p["cond_jaxpr"]
            f = self.jaxpr(p["body_jaxpr"].jaxpr, trips, key + ("body_jaxpr",), depth + 1)
            # The condition runs once more than the body, on every execution; batched by vmap,
            # once more in every trip, whose results are then selected per member.
            batched = bool(cj.out_avals[0].shape)
            f = f + self.jaxpr(cj.jaxpr, trips * (1 + batched) + m, key + ("cond_jaxpr",),
                               depth + 1)
            if batched:
                f = f + Flops(other=trips * sum(
                    _size(v.aval) for v in eqn.outvars if _floating(v.aval)))
            self._record(key, "while", eqn, depth, m, trips, f, how, at)
            return f
        if name == "cond":
            branches = p["branches"]
            if self.measured is not None:
                f = Flops()
                for j, b in enumerate(branches):
                    bk = key + ("branches", j)
                    f = f + self.jaxpr(b.jaxpr, float(self.measured[bk]), bk, depth + 1)
                self._record(key, "cond", eqn, depth, m, m, f, MEASURED, at)
                return f
            # Each branch walked on its own; the costlier one's loops are kept.
            best = None
            for j, b in enumerate(branches):
                sub = _Walker(None, self.while_trips)
                bf = sub.jaxpr(b.jaxpr, m, key + ("branches", j), depth + 1)
                self.unknown |= sub.unknown
                if best is None or bf.total > best[0].total:
                    best = (bf, sub.loops)
            f, loops = best if best is not None else (Flops(), [])
            self.loops.extend(loops)
            self._record(key, "cond", eqn, depth, m, m, f, MAX_BRANCH, at)
            return f
        subs = _sub_jaxprs(p)
        if subs:  # call-like: transparent, no loop of its own
            f = Flops()
            for j, (s, _) in enumerate(subs):
                f = f + self.jaxpr(s, m, key + (name, j), depth)
            return f
        return _leaf(eqn, self.unknown) * m


def count_jaxpr(closed: jcore.ClosedJaxpr, measured: Mapping[tuple, float] | None = None,
                while_trips: float = 1.0) -> Count:
    """FLOPs of one call of `closed` (conventions: module docstring).

    measured: `measure_trips`'s counts (every while and cond of this jaxpr), else each while
    runs `while_trips` trips per execution and each cond its costlier branch."""
    w = _Walker(measured, while_trips)
    f = w.jaxpr(closed.jaxpr, 1.0, (), 0)
    return Count(f, tuple(w.loops), frozenset(w.unknown))


def count_fn(fn: Callable, *args, while_trips: float = 1.0) -> Count:
    """`count_jaxpr` of fn traced at args (arrays or `jax.ShapeDtypeStruct`s)."""
    return count_jaxpr(jax.make_jaxpr(fn)(*args), while_trips=while_trips)


# ---- run-time trip counts -----------------------------------------------------------------------


def _eqn_sites(eqn: jcore.JaxprEqn, k: tuple) -> list[tuple]:
    """Keys of the counters of eqn (at key k) and under it: every while (its body trips) and
    every cond branch (its runs)."""
    name, p = eqn.primitive.name, eqn.params
    if name == "scan":
        return _sites(p["jaxpr"].jaxpr, k + ("jaxpr",))
    if name == "while":
        if _sites(p["cond_jaxpr"].jaxpr, k + ("cond_jaxpr",)):
            raise NotImplementedError(f"a loop inside a while condition ({_where(eqn)})")
        return [k, *_sites(p["body_jaxpr"].jaxpr, k + ("body_jaxpr",))]
    if name == "cond":
        out = []
        for j, b in enumerate(p["branches"]):
            out += [k + ("branches", j), *_sites(b.jaxpr, k + ("branches", j))]
        return out
    out = []
    for j, (s, _) in enumerate(_sub_jaxprs(p)):
        out += _sites(s, k + (name, j))
    return out


def _sites(jaxpr: jcore.Jaxpr, key: tuple) -> list[tuple]:
    """Counter keys of every equation of jaxpr (`_eqn_sites`), in walk order."""
    out = []
    for i, eqn in enumerate(jaxpr.eqns):
        out += _eqn_sites(eqn, key + (i,))
    return out


def _interpret(jaxpr: jcore.Jaxpr, consts: Sequence, args: Sequence, key: tuple,
               counts: dict[tuple, jax.Array]) -> list:
    """Evaluate jaxpr (traced inside jit) with every while and cond rebuilt to add its trips to
    `counts` (updated in place with traced values); equations without counters under them are
    bound as they are."""
    env: dict = {}

    def read(v):
        return v.val if isinstance(v, jcore.Literal) else env[v]

    for v, x in zip(jaxpr.constvars, consts, strict=True):
        env[v] = x
    for v, x in zip(jaxpr.invars, args, strict=True):
        env[v] = x
    for i, eqn in enumerate(jaxpr.eqns):
        k, name, p = key + (i,), eqn.primitive.name, eqn.params
        inv = [read(v) for v in eqn.invars]
        if name == "while":
            outs = _interpret_while(eqn, inv, k, counts)
        elif name == "cond":
            outs = _interpret_cond(eqn, inv, k, counts)
        elif not _eqn_sites(eqn, k):
            bound = eqn.primitive.get_bind_params(p)  # (subfuns, params) in older jax
            subfuns, bind_params = bound if isinstance(bound, tuple) else ((), bound)
            with eqn.ctx.manager:  # the equation's own config (e.g. matmul precision)
                outs = eqn.primitive.bind(*subfuns, *inv, **bind_params)
            outs = outs if eqn.primitive.multiple_results else [outs]
        elif name == "scan":
            outs = _interpret_scan(eqn, inv, k, counts)
        else:  # call-like with a loop inside: evaluated inline, so its loops can count
            subs = _sub_jaxprs(p)
            if len(subs) != 1:
                raise NotImplementedError(f"{name} with loops inside ({_where(eqn)})")
            (body, body_consts), = subs
            outs = _interpret(body, body_consts, inv, k + (name, 0), counts)
        for v, x in zip(eqn.outvars, outs, strict=True):
            env[v] = x
    return [read(v) for v in jaxpr.outvars]


def _interpret_scan(eqn: jcore.JaxprEqn, inv: list, k: tuple,
                    counts: dict[tuple, jax.Array]) -> list:
    """A scan equation evaluated with its body's counters in the carry."""
    p = eqn.params
    body = p["jaxpr"]
    nc, ncarry = p["num_consts"], p["num_carry"]
    consts, init, xs = inv[:nc], inv[nc:nc + ncarry], inv[nc + ncarry:]
    bk = k + ("jaxpr",)
    sites = _sites(body.jaxpr, bk)

    def step(carry, x):
        c, cnt = carry
        local = dict(zip(sites, cnt, strict=True))
        outs = _interpret(body.jaxpr, body.consts, [*consts, *c, *x], bk, local)
        return (outs[:ncarry], [local[s] for s in sites]), outs[ncarry:]

    (carry, cnt), ys = jax.lax.scan(step, (init, [counts[s] for s in sites]), xs,
                                    length=p["length"], reverse=p["reverse"],
                                    unroll=p["unroll"])
    counts.update(zip(sites, cnt, strict=True))
    return [*carry, *ys]


def _interpret_while(eqn: jcore.JaxprEqn, inv: list, k: tuple,
                     counts: dict[tuple, jax.Array]) -> list:
    """A while equation evaluated with its trip counter and its body's counters in the carry."""
    p = eqn.params
    cj, bj = p["cond_jaxpr"], p["body_jaxpr"]
    cn, bn = p["cond_nconsts"], p["body_nconsts"]
    cconsts, bconsts, init = inv[:cn], inv[cn:cn + bn], inv[cn + bn:]
    bk = k + ("body_jaxpr",)
    sites = [k] + _sites(bj.jaxpr, bk)
    batched = bool(cj.out_avals[0].shape)

    def cond(carry):
        pred = _interpret(cj.jaxpr, cj.consts, [*cconsts, *carry[0]], k + ("cond_jaxpr",), {})[0]
        # A loop batched by vmap keeps one predicate per member (its body selects per member);
        # the loop runs while any member's holds, as the while primitive's lowering does.
        return jnp.any(pred)

    def body(carry):
        c, cnt = carry
        local = dict(zip(sites, cnt, strict=True))
        local[k] = local[k] + 1
        outs = _interpret(bj.jaxpr, bj.consts, [*bconsts, *c], bk, local)
        if batched:  # members whose predicate is false keep their carry (the lowering's select)
            pred = _interpret(cj.jaxpr, cj.consts, [*cconsts, *c], k + ("cond_jaxpr",), {})[0]
            outs = [jnp.where(jnp.reshape(pred, pred.shape + (1,) * (o.ndim - pred.ndim)), o,
                              old) for o, old in zip(outs, c, strict=True)]
        return outs, [local[s] for s in sites]

    out, cnt = jax.lax.while_loop(cond, body, (list(init), [counts[s] for s in sites]))
    counts.update(zip(sites, cnt, strict=True))
    return out


def _interpret_cond(eqn: jcore.JaxprEqn, inv: list, k: tuple,
                    counts: dict[tuple, jax.Array]) -> list:
    """A cond equation evaluated with each branch adding one to its own counter."""
    branches = eqn.params["branches"]
    index, ops = inv[0], inv[1:]
    sites = _eqn_sites(eqn, k)

    def branch(j):
        bk = k + ("branches", j)

        def run(cnt, *xs):
            local = dict(zip(sites, cnt, strict=True))
            local[bk] = local[bk] + 1
            outs = _interpret(branches[j].jaxpr, branches[j].consts, xs, bk, local)
            return list(outs), [local[s] for s in sites]

        return run

    outs, cnt = jax.lax.switch(index, [branch(j) for j in range(len(branches))],
                               [counts[s] for s in sites], *ops)
    counts.update(zip(sites, cnt, strict=True))
    return outs


def measure_trips(fn: Callable, *args) -> tuple[dict[tuple, float], object]:
    """Run fn(*args) once through the counting interpreter (jitted; args are not donated).

    → (counts: while key → body trips and cond branch key → runs, per call, for
    `count_jaxpr(make_jaxpr(fn)(*args), measured=counts)`; fn's result)."""
    closed, shape = jax.make_jaxpr(fn, return_shape=True)(*args)
    sites = _sites(closed.jaxpr, ())
    leaves = jax.tree.leaves(args)

    def run(leaves):
        counts = {s: jnp.zeros((), jnp.int32) for s in sites}  # exact, unlike float32
        outs = _interpret(closed.jaxpr, closed.consts, leaves, (), counts)
        return outs, [counts[s] for s in sites]

    outs, cnt = jax.jit(run)(leaves)
    result = jax.tree.unflatten(jax.tree.structure(shape), outs)
    return {s: float(c) for s, c in zip(sites, cnt, strict=True)}, result


# ---- the trainer's pieces -------------------------------------------------------------------


def piece_counts(config: TrainConfig, seeds: int, while_trips: float = 1.0,
                 measure: bool = False) -> list[dict]:
    """Per piece of a round with S = seeds members: {piece, seeds, per_round, count}, count a
    `Count` of one call. Pieces the schedule never calls are left out, as bench_trainer does.

    measure: run each piece once on a filled state with the counting interpreter (see the module
    docstring); otherwise nothing runs, the state is abstract."""
    program, runner, keys, hp, n_sac = setup(config, seeds)
    cfg = program.config
    fns = runner.pieces(n_sac, cfg.f_steps)
    weights = calls_per_round(cfg)
    state = (filled(fns, runner.init(keys, hp)) if measure
             else jax.eval_shape(runner.init, keys, hp))
    rows = []
    for row, piece in row_names(n_sac, cfg.f_steps).items():
        if weights[piece] == 0.0:
            continue
        print(f"  {row} ...", file=sys.stderr, flush=True)
        closed = jax.make_jaxpr(fns[piece])(state)
        measured = None
        if measure and _sites(closed.jaxpr, ()):
            measured, (state, _) = measure_trips(fns[piece], state)
        elif measure:  # nothing to count: the piece itself advances the state, as in the bench
            state, _ = fns[piece](state)
        rows.append({"piece": row, "seeds": seeds, "per_round": weights[piece],
                     "count": count_jaxpr(closed, measured, while_trips)})
    return rows


# ---- achieved rates -----------------------------------------------------------------------------


def read_times(path: str) -> dict[tuple[str, int], dict]:
    """bench_trainer's CSV → {(piece, seeds): row} with call_ms and round_ms as floats."""
    out = {}
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            r = dict(r, call_ms=float(r["call_ms"]), round_ms=float(r["round_ms"]),
                     per_round=float(r["per_round"]))
            out[(r["piece"], int(r["seeds"]))] = r
    return out


def tflops(flops: float, ms: float) -> float:
    """flops done in ms milliseconds → TFLOP/s."""
    return flops / (ms * 1e-3) / 1e12 if ms > 0 else float("nan")


def _trips_text(count: Count) -> str:
    """The loop nest that holds most of the FLOPs: 'scan 50 > scan 1', '*' on a count that is
    an assumption, 'm' on a measured one (average trips per run)."""
    parts, depth, prefix = [], 0, None
    while True:
        inner = [lp for lp in count.loops if lp.depth == depth and lp.kind != "cond"
                 and (prefix is None or lp.key[:len(prefix)] == prefix)]
        if not inner:
            return " > ".join(parts) or "-"
        lp = max(inner, key=lambda x: x.flops.total)
        if count.flops.total and lp.flops.total < 0.05 * count.flops.total:
            return " > ".join(parts) or "-"
        mark = {ASSUMED: "*", MEASURED: "m"}.get(lp.how, "")
        parts.append(f"{lp.kind} {lp.per_run:.4g}{mark}")
        depth, prefix = lp.depth + 1, lp.key


def report(config: TrainConfig, rows: list[dict], times: dict | None, peak: float,
           show_loops: bool) -> list[dict]:
    """Print one table per seed count; → flat rows (GFLOP per call and per round, rates)."""
    out = []
    for s in sorted({r["seeds"] for r in rows}):
        got = [r for r in rows if r["seeds"] == s]
        head = (f"{'piece':<12} {'seeds':>5} {'loops':<30} {'GFLOP/call':>11} {'matmul%':>7} "
                f"{'per_round':>9} {'GFLOP/round':>11}")
        if times is not None:
            head += f" {'call_ms':>9} {'TFLOP/s':>8} {'%peak':>6}"
        print(head)
        print("-" * len(head))
        round_flops, round_ms, timed, warnings = 0.0, 0.0, True, []
        for r in got:
            c: Count = r["count"]
            g = c.flops.total / 1e9
            per_round = g * r["per_round"]
            round_flops += c.flops.total * r["per_round"]
            mm = 100 * c.flops.matmul / c.flops.total if c.flops.total else 0.0
            line = (f"{r['piece']:<12} {s:>5} {_trips_text(c):<30} {g:>11.4g} {mm:>7.1f} "
                    f"{r['per_round']:>9.4g} {per_round:>11.4g}")
            flat = {"piece": r["piece"], "seeds": s, "gflop_call": g, "matmul_frac": mm / 100,
                    "per_round": r["per_round"], "gflop_round": per_round,
                    "assumed": c.assumed}
            if times is not None:
                t = times.get((r["piece"], s))
                if t is None:
                    timed = False
                    line += f" {'-':>9} {'-':>8} {'-':>6}"
                else:
                    # Timings of another env, preset, utd or schedule would give a
                    # meaningless rate (CSVs of older bench_trainer runs have no preset).
                    if (t.get("env", config.env) != config.env
                            or t.get("preset", config.preset) != config.preset
                            or not math.isclose(t["per_round"], r["per_round"], rel_tol=1e-6)):
                        warnings.append(f"{r['piece']} (seeds {s}): the CSV's env "
                                        f"{t.get('env')} / preset {t.get('preset', '?')} / "
                                        f"per_round {t['per_round']:.4g} differ from "
                                        f"{config.env} / {config.preset} / "
                                        f"{r['per_round']:.4g}")
                    rate = tflops(c.flops.total, t["call_ms"])
                    round_ms += t["call_ms"] * r["per_round"]
                    line += f" {t['call_ms']:>9.3f} {rate:>8.3f} {100 * rate / peak:>6.2f}"
                    flat.update(call_ms=t["call_ms"], tflops=rate, peak_frac=rate / peak,
                                device=t.get("device", ""))
            print(line)
            out.append(flat)
        print(f"seeds={s}: {round_flops / 1e9:.4g} GFLOP per round of "
              f"{config.num_envs * horizon(config)} env steps")
        if times is not None:
            if timed and round_ms > 0:
                rate = tflops(round_flops, round_ms)
                devs = {times[(r['piece'], s)].get("device", "") for r in got}
                print(f"seeds={s}: {round_ms:.2f} ms per round → {rate:.3f} TFLOP/s, "
                      f"{100 * rate / peak:.2f}% of {peak:g} TFLOP/s ({', '.join(devs)})")
            else:
                print(f"seeds={s}: not every piece is in the times CSV, no round rate")
            for w in warnings:
                print(f"warning: {w}")
        flagged = [(r["piece"], lp) for r in got for lp in r["count"].data_dependent]
        if flagged:
            print("data-dependent loops (runs, trips = body runs per call; GFLOP per trip):")
            for piece, lp in flagged:
                per_trip = lp.flops.total / lp.trips / 1e9 if lp.trips else 0.0
                print(f"  {piece:<12} {lp.kind:<5} {lp.how:<10} runs {lp.runs:>8.4g} trips "
                      f"{lp.trips:>9.4g}  {per_trip:>10.4g} GFLOP/trip  {lp.where}")
        if show_loops:
            print("loops (runs, trips per run, GFLOP under the loop per call):")
            for r in got:
                for lp in r["count"].loops:
                    print(f"  {r['piece']:<12} {'  ' * lp.depth}{lp.kind} x{lp.per_run:.4g} "
                          f"({lp.how}) runs {lp.runs:.4g}: {lp.flops.total / 1e9:.4g} GFLOP  "
                          f"{lp.where}")
        unknown = sorted(set().union(*(r["count"].unknown for r in got)))
        if unknown:
            print(f"counted as elementwise (1 FLOP per output element): {', '.join(unknown)}")
        print()
    return out


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    add_run_args(p, preset="official",
                 set_help=". Defaults here: cnml_outer_points=255, buffer_capacity=1_000_000")
    p.add_argument("--times", default=None, metavar="CSV",
                   help="bench_trainer's CSV (build/bench_trainer.csv): achieved TFLOP/s")
    p.add_argument("--peak-tflops", type=float, default=495.0,
                   help="peak for the %%peak column, TFLOP/s (default 495: the H100 SXM's "
                        "dense TF32 tensor-core figure)")
    p.add_argument("--while-trips", type=float, default=1.0,
                   help="trips per run assumed for a data-dependent while loop (default 1)")
    p.add_argument("--measure-trips", action="store_true",
                   help="run each piece once on a filled state to count the data-dependent "
                        "loops' trips and branches (compiles and runs every piece)")
    p.add_argument("--loops", action="store_true", help="print every loop of every piece")
    args = p.parse_args(argv)
    if not args.peak_tflops > 0 or args.while_trips < 0:
        p.error("--peak-tflops must be positive and --while-trips >= 0")
    config, seed_list = run_from_args(
        p, args, defaults={"cnml_outer_points": 255, "buffer_capacity": 1_000_000})
    times = read_times(args.times) if args.times else None
    print(f"{config.env} ({config.preset}), curriculum {config.curriculum}; FLOPs per call of "
          f"each piece, loops' trip counts multiplied in", flush=True)
    rows = []
    for s in seed_list:
        rows += piece_counts(config, s, args.while_trips, args.measure_trips)
    return report(config, rows, times, args.peak_tflops, args.loops)


if __name__ == "__main__":
    main(sys.argv[1:])
