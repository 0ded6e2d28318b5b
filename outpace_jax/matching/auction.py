"""Bertsekas auction for the asymmetric assignment problem (K goals <= N candidates), in JAX.

Forward auction with Jacobi (parallel) bidding: every unassigned goal bids for its cheapest
candidate, raising its price by (second-best - best) + eps; each candidate takes its highest
bid. Under eps-scaling the prices carried over from earlier phases break the asymmetric
optimality condition (unassigned candidates must be no dearer than assigned ones), so every
phase ends with reverse steps (Bertsekas & Castanon 1992): an unassigned candidate priced
above lambda = min assigned price either lowers its price to lambda or takes a goal from its
current candidate by offering it a better deal. With that, each phase ends with all goals
assigned, eps-complementary slackness and the asymmetric condition, so the gap is <= K eps.

All in normalised units: rows shifted to min 0 and scaled to [0, 1] (see `_core.prepare`).
eps schedule: eps_init, then after each phase eps <- max(eps_final, min(eps, s_max) / theta),
where s_max is the largest slack of any goal (phases that would release no goal are
skipped); stop when the phase's dual gap G <= tolerance or eps reached
eps_final = max(tolerance / K, 2^-22) (float32 cannot resolve finer price steps on [0, 2]).
"""

from __future__ import annotations

import functools
import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import lax

from outpace_jax.matching import _core

__all__ = ["assign_auction", "auction_solve"]

EPS_FLOOR = 2.0**-22


class _State(NamedTuple):
    p: jax.Array  # [N] prices (normalised)
    obj: jax.Array  # [K] candidate of goal, N = none
    own: jax.Array  # [N] goal of candidate, K = none
    eps: jax.Array  # []
    rounds: jax.Array  # [] int32, forward + reverse rounds
    rev_rounds: jax.Array  # [] int32
    phases: jax.Array  # [] int32
    gap: jax.Array  # [] last phase's float32 dual gap (normalised)
    done: jax.Array  # [] bool
    capped: jax.Array  # [] bool


def _top2_min(u: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Row-wise argmin, min and second min of u [S, M] (second = +inf when M == 1)."""
    j1 = jnp.argmin(u, axis=1)
    u1 = jnp.take_along_axis(u, j1[:, None], axis=1)[:, 0]
    col = jnp.arange(u.shape[1])
    u2 = jnp.min(jnp.where(col[None, :] == j1[:, None], jnp.inf, u), axis=1)
    return j1.astype(jnp.int32), u1, u2


def _forward_round(cn, st: _State, rows, idx, valid):
    """Jacobi bids of goals idx [S] (rows = cn[idx], valid [S]) against all candidates."""
    k, n = cn.shape
    u = rows + st.p[None, :]
    j1, u1, u2 = _top2_min(u)
    pj = st.p[j1]
    bid = pj + (u2 - u1) + st.eps
    # Progress even when eps is below one ulp of the price.
    bid = jnp.maximum(bid, jnp.nextafter(pj, jnp.inf))
    bid = jnp.where(valid, bid, -jnp.inf)
    best = jnp.full(n, -jnp.inf).at[j1].max(bid)
    winner = jnp.full(n, k, jnp.int32).at[j1].min(
        jnp.where(valid & (bid >= best[j1]), idx, k))
    won = winner < k
    old = jnp.where(won, st.own, k)
    obj = st.obj.at[old].set(n, mode="drop")
    obj = obj.at[jnp.where(won, winner, k)].set(jnp.arange(n, dtype=jnp.int32), mode="drop")
    own = jnp.where(won, winner, st.own)
    p = jnp.where(won, best, st.p)
    return st._replace(p=p, obj=obj, own=own)


def _reverse_round(cn, st: _State, lam, cols, idx, valid):
    """Jacobi reverse bids of unassigned candidates idx [S] (cols = cn[:, idx]) priced > lam."""
    k, n = cn.shape
    rows = jnp.arange(k)
    up = cn[rows, st.obj] + st.p[st.obj]  # every goal is assigned here
    beta = up[:, None] - cols  # [K, S] what candidate j gains from goal i
    i1 = jnp.argmax(beta, axis=0).astype(jnp.int32)
    b1 = jnp.take_along_axis(beta, i1[None, :], axis=0)[0]
    b2 = jnp.max(jnp.where(rows[:, None] == i1[None, :], -jnp.inf, beta), axis=0)
    pbid = jnp.maximum(lam, b2 - st.eps)
    newu = jnp.take_along_axis(cols, i1[None, :], axis=0)[0] + pbid
    bidding = valid & (b1 - st.eps > lam) & (newu < up[i1])
    retire = valid & ~bidding
    offer = jnp.where(bidding, newu, jnp.inf)
    best = jnp.full(k, jnp.inf).at[i1].min(offer)
    wobj = jnp.full(k, n, jnp.int32).at[i1].min(
        jnp.where(bidding & (offer <= best[i1]), idx, n))
    gets = wobj < n
    own = st.own.at[jnp.where(gets, st.obj, n)].set(k, mode="drop")
    own = own.at[jnp.where(gets, wobj, n)].set(rows.astype(jnp.int32), mode="drop")
    obj = jnp.where(gets, wobj, st.obj)
    p = st.p.at[jnp.where(retire, idx, n)].set(lam, mode="drop")
    won_bid = bidding & (wobj[i1] == idx)
    p = p.at[jnp.where(won_bid, idx, n)].set(pbid, mode="drop")
    return st._replace(p=p, obj=obj, own=own)


def _phase_end(cn, st: _State, lam, eps_final, tol, theta, max_rounds):
    """Raise unassigned prices to lambda (keeps eps-CS, tightens the dual), measure the gap,
    pick the next eps and release the goals that violate it. The phase count is capped by
    max_rounds too (a phase that releases nobody costs no round), and a non-finite eps ends
    the solve, so the phase loop terminates whatever the (traced) parameters are."""
    k, n = cn.shape
    assigned_obj = st.own < k
    pt = jnp.where(assigned_obj, st.p, jnp.maximum(st.p, lam))
    v = jnp.min(cn + pt[None, :], axis=1)
    all_in = jnp.all(st.obj < n)
    objc = jnp.minimum(st.obj, n - 1)
    slack = jnp.maximum(cn[jnp.arange(k), objc] + pt[objc] - v, 0.0)
    extra = jnp.sum(jnp.where(assigned_obj, 0.0, pt - lam))
    gap = jnp.where(all_in, jnp.sum(slack) + extra, jnp.inf)
    capped = st.capped | (st.phases + 1 >= max_rounds)
    done = (gap <= tol) | (st.eps <= eps_final) | capped | ~jnp.isfinite(st.eps)
    # Dynamic schedule: divide the largest slack actually present, not the nominal eps, so
    # phases that would release nobody are skipped.
    eps_next = jnp.maximum(eps_final, jnp.minimum(st.eps, jnp.max(slack)) / theta)
    release = ~done & (slack > eps_next)
    own = st.own.at[jnp.where(release, st.obj, n)].set(k, mode="drop")
    obj = jnp.where(release, n, st.obj)
    return st._replace(p=pt, obj=obj, own=own, gap=gap, done=done, capped=capped,
                       eps=jnp.where(done, st.eps, eps_next), phases=st.phases + 1)


def _solve_batched(cn, p0, obj0, done0, eps_init, tolerance, theta, max_rounds, sparse,
                   unroll):
    """The auction on a batch: cn [B, K, N], p0 [B, N], obj0 [B, K], the rest [B].

    Per-problem arithmetic is vmapped; the control flow is global, so whether a round sweeps
    all rows or gathers the few bidders is decided for the whole batch (a plain vmap would
    turn that lax.cond into a select and always pay for the dense sweep). A problem with no
    bidders is a no-op in a round, and finished problems are frozen at phase ends. Each trip
    of a round loop runs `unroll` rounds (the surplus ones are no-ops), because on a GPU every
    trip (and every lax.cond) waits for its predicate on the host.
    """
    bsz, k, n = cn.shape
    eps_final = jnp.maximum(tolerance / k, EPS_FLOOR)
    ar_k = jnp.arange(k, dtype=jnp.int32)
    own0 = jax.vmap(lambda o: jnp.full(n, k, jnp.int32).at[o].set(ar_k, mode="drop"))(obj0)
    st0 = _State(
        p=p0.astype(jnp.float32), obj=obj0.astype(jnp.int32), own=own0,
        eps=jnp.maximum(eps_init.astype(jnp.float32), eps_final),
        rounds=jnp.zeros(bsz, jnp.int32), rev_rounds=jnp.zeros(bsz, jnp.int32),
        phases=jnp.zeros(bsz, jnp.int32),
        gap=jnp.where(done0, 0.0, jnp.inf).astype(jnp.float32),
        done=done0, capped=jnp.zeros(bsz, bool))
    if n == 1:
        # One candidate (so K = 1): assigned from the start. Bidding would need a second-best
        # candidate; without one the bid is +inf and the phase loop never ends.
        return st0._replace(obj=jnp.zeros((bsz, 1), jnp.int32), own=jnp.zeros((bsz, 1), jnp.int32),
                            gap=jnp.zeros(bsz, jnp.float32), done=jnp.ones(bsz, bool)), eps_final
    sp_rows = min(sparse, k)
    sp_cols = min(sparse, n)
    vfwd = jax.vmap(_forward_round)
    vrev = jax.vmap(_reverse_round)

    def fwd_active(st):
        return (st.obj == n) & ((st.rounds < max_rounds) & ~st.done)[:, None]

    def fwd_dense(st, act):
        return vfwd(cn, st, cn, jnp.broadcast_to(ar_k, (bsz, k)), act)

    def fwd_sparse(st, act):
        idx = jax.vmap(lambda a: jnp.nonzero(a, size=sp_rows, fill_value=k)[0])(act)
        idx = idx.astype(jnp.int32)
        rows = jnp.take_along_axis(cn, jnp.minimum(idx, k - 1)[:, :, None], axis=1)
        return vfwd(cn, st, rows, idx, idx < k)

    def fwd_round(st):
        act = fwd_active(st)
        nb = jnp.sum(act, axis=1)
        if sparse > 0 and sp_rows < k:
            new = lax.cond(jnp.max(nb) <= sp_rows, fwd_sparse, fwd_dense, st, act)
        else:
            new = fwd_dense(st, act)
        return new._replace(rounds=st.rounds + (nb > 0))

    def fwd_body(st):
        for _ in range(unroll):
            st = fwd_round(st)
        return st

    def phase(st):
        st_in = st
        st = lax.while_loop(lambda s: jnp.any(fwd_active(s)), fwd_body, st)
        lam = jnp.min(jnp.where(st.own < k, st.p, jnp.inf), axis=1)

        def rev_active(st):
            ok = (st.rounds < max_rounds) & ~st.done & jnp.all(st.obj < n, axis=1)
            return (st.own == k) & (st.p > lam[:, None]) & ok[:, None]

        def rev_dense(st, act):
            return vrev(cn, st, lam, cn, jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32),
                                                          (bsz, n)), act)

        def rev_sparse(st, act):
            idx = jax.vmap(lambda a: jnp.nonzero(a, size=sp_cols, fill_value=n)[0])(act)
            idx = idx.astype(jnp.int32)
            cols = jnp.take_along_axis(cn, jnp.minimum(idx, n - 1)[:, None, :], axis=2)
            return vrev(cn, st, lam, cols, idx, idx < n)

        def rev_round(st):
            act = rev_active(st)
            nb = jnp.sum(act, axis=1)
            if sparse > 0 and sp_cols < n:
                new = lax.cond(jnp.max(nb) <= sp_cols, rev_sparse, rev_dense, st, act)
            else:
                new = rev_dense(st, act)
            busy = nb > 0
            return new._replace(rounds=st.rounds + busy, rev_rounds=st.rev_rounds + busy)

        def rev_body(st):
            for _ in range(unroll):
                st = rev_round(st)
            return st

        if n > k:
            st = lax.while_loop(lambda s: jnp.any(rev_active(s)), rev_body, st)
        st = st._replace(capped=st.rounds >= max_rounds)
        new = jax.vmap(_phase_end)(cn, st, lam, eps_final, tolerance, theta, max_rounds)
        frozen = st_in.done
        return jax.tree.map(
            lambda a, b: jnp.where(frozen.reshape(frozen.shape + (1,) * (a.ndim - 1)), a, b),
            st_in, new)

    st = lax.while_loop(lambda s: jnp.any(~s.done), phase, st0)
    return st, eps_final


@functools.cache
def _solver(sparse: int, unroll: int):
    @jax.custom_batching.custom_vmap
    def solve(cn, p0, obj0, done0, eps_init, tolerance, theta, max_rounds):
        args = (cn, p0, obj0, done0, eps_init, tolerance, theta, max_rounds)
        out = _solve_batched(*(a[None] for a in args), sparse, unroll)
        return jax.tree.map(lambda x: x[0], out)

    @solve.def_vmap
    def _rule(axis_size, in_batched, *args):
        args = [a if b else jnp.broadcast_to(a, (axis_size,) + a.shape)
                for a, b in zip(args, in_batched, strict=True)]
        out = _solve_batched(*args, sparse, unroll)
        return out, jax.tree.map(lambda _: True, out)

    return solve


@partial(jax.jit, static_argnames=("sparse", "unroll"))
def auction_solve(cn, p0, obj0, done0, eps_init, tolerance, theta, max_rounds, *, sparse=32,
                  unroll=1):
    """Core auction on a normalised cost cn [K, N] in [0, 1] (no NaN/inf), K <= N (N = 1: the
    single candidate, no bidding).

    p0 [N] initial prices, obj0 [K] initial candidates (N = unassigned; must be consistent and
    distinct), done0 [] skip everything, eps_init / tolerance (total normalised gap) / theta /
    max_rounds traced scalars. sparse: static; rounds with <= sparse bidders gather only those
    rows (columns) instead of sweeping the whole matrix (0: always dense). Under vmap the
    batch is solved together (custom_vmap) with that choice made for the whole batch.
    unroll: static, rounds per loop trip (fewer host round trips on a GPU; same answer).
    Returns (state, eps_final).
    """
    args = (cn.astype(jnp.float32), jnp.asarray(p0, jnp.float32), jnp.asarray(obj0, jnp.int32),
            jnp.asarray(done0, bool), jnp.asarray(eps_init, jnp.float32),
            jnp.asarray(tolerance, jnp.float32), jnp.asarray(theta, jnp.float32),
            jnp.asarray(max_rounds, jnp.int32))
    if int(unroll) < 1:
        raise ValueError(f"unroll must be >= 1, got {unroll}")
    return _solver(int(sparse), int(unroll))(*args)


def _complete(obj, own, k, n):
    """Give every unassigned goal (obj == n) a distinct free candidate (after a capped run)."""
    free = jnp.nonzero(own == k, size=k, fill_value=n - 1)[0].astype(jnp.int32)
    unas = obj == n
    rank = jnp.cumsum(unas) - 1
    return jnp.where(unas, free[jnp.clip(rank, 0, k - 1)], obj)


def hungarian_cols(c: jax.Array) -> jax.Array:
    """optax's Hungarian on a finite c [K, N] -> cols int32 [K]."""
    i, j = optax.assignment.hungarian_algorithm(c)
    return jnp.zeros(c.shape[0], jnp.int32).at[i].set(j.astype(jnp.int32))


@partial(jax.jit, static_argnames=("fallback", "detect_degenerate", "warm_topk", "sparse",
                                   "unroll"))
def _auction_impl(cost, tolerance, eps_init, theta, max_rounds, init_prices, *, fallback,
                  detect_degenerate, warm_topk, sparse, unroll):
    k, n = cost.shape
    pr = _core.prepare(cost)
    if n == 1:
        cols = jnp.zeros(1, jnp.int32)
        return _core.Assignment(
            cols=cols, total_cost=_core.total_cost(pr.cs, cols),
            gap_bound=jnp.where(jnp.isfinite(pr.cs[0, 0]), 0.0, jnp.inf),
            converged=jnp.asarray(True), iterations=jnp.int32(0),
            max_iterations=jnp.asarray(max_rounds, jnp.int32), capped=jnp.asarray(False),
            info=_info_empty(pr))
    tol = jnp.asarray(tolerance, jnp.float32)
    if detect_degenerate:
        deg_gap = _core.quick_gap(pr.cn, pr.topk_cols, pr.topk_prices)
        degenerate = deg_gap <= tol
    else:
        degenerate = jnp.asarray(False)
    if init_prices is not None:
        p0 = (init_prices - jnp.min(init_prices)) / pr.scale
    elif warm_topk:
        p0 = pr.topk_prices
    else:
        p0 = jnp.zeros(n, jnp.float32)
    p0 = jnp.where(degenerate, pr.topk_prices, p0)
    obj0 = jnp.where(degenerate, pr.topk_cols, n)
    st, eps_final = auction_solve(pr.cn, p0, obj0, degenerate, eps_init, tol, theta,
                                  max_rounds, sparse=sparse, unroll=unroll)
    converged = ~st.capped & jnp.all(st.obj < n)
    cols = _complete(st.obj, st.own, k, n)
    prices = st.p * pr.scale
    used_fallback = jnp.asarray(False)
    if fallback:
        # A 0-or-1-trip while_loop instead of lax.cond: under vmap a cond would run the
        # Hungarian for every problem; this runs it only when some problem needs it.
        def fb(carry):
            _, _, _, _ = carry
            return (jnp.asarray(False), hungarian_cols(pr.cn), jnp.zeros_like(prices),
                    jnp.asarray(True))

        _, cols, prices, used_fallback = lax.while_loop(
            lambda c: c[0], fb, (~converged, cols, prices, used_fallback))
    gap = _core.dual_gap_bound(pr.cs, cols, prices)
    gap = jnp.where(used_fallback, jnp.where(jnp.isfinite(gap), 0.0, gap), gap)
    info = {
        "rounds": st.rounds, "reverse_rounds": st.rev_rounds, "phases": st.phases,
        "eps_final": eps_final * pr.scale, "degenerate": degenerate,
        "fallback_used": used_fallback, "n_invalid": pr.n_invalid,
        "n_forbidden": pr.n_forbidden, "scale": pr.scale, "prices": prices,
    }
    return _core.Assignment(cols=cols, total_cost=_core.total_cost(pr.cs, cols),
                            gap_bound=gap, converged=converged | used_fallback,
                            iterations=st.rounds, max_iterations=jnp.asarray(max_rounds, jnp.int32),
                            capped=st.capped, info=info)


def check_params(**values) -> None:
    """ValueError naming the first concrete auction parameter out of range (traced ones cannot
    be checked; the loops still terminate, see `_phase_end`)."""
    rules = {"tolerance": (lambda v: v >= 0, ">= 0"), "eps_init": (lambda v: v > 0, "> 0"),
             "theta": (lambda v: v > 1, "> 1"), "max_rounds": (lambda v: v >= 1, ">= 1")}
    for name, v in values.items():
        if isinstance(v, jax.core.Tracer):
            continue
        x = float(np.asarray(v))  # np: under a jit trace jnp.asarray(0.2) is a tracer
        ok, what = rules[name]
        if not (math.isfinite(x) and ok(x)):
            raise ValueError(f"{name}={v!r} must be finite and {what}")


def _info_empty(pr):
    z = jnp.int32(0)
    return {"rounds": z, "reverse_rounds": z, "phases": z, "eps_final": jnp.float32(0.0),
            "degenerate": jnp.asarray(True), "fallback_used": jnp.asarray(False),
            "n_invalid": pr.n_invalid, "n_forbidden": pr.n_forbidden, "scale": pr.scale,
            "prices": jnp.zeros(pr.cs.shape[1], jnp.float32)}


def assign_auction(cost, *, tolerance=1e-4, eps_init=0.2, theta=5.0, max_rounds=20_000,
                   init_prices=None, fallback=True, detect_degenerate=True, warm_topk=False,
                   sparse=32, unroll=1, validate=True) -> _core.Assignment:
    """Auction assignment of cost [K, N] (K <= N): near-optimal, certified.

    tolerance: target total gap as a fraction of the cost scale R (R = finite cost range after
    row-min shift, at most 2x a feasible cost; see `_core.prepare`); eps_final =
    max(tolerance / K, 2^-22) in those units, so gap_bound <= K * eps_final * R (+ float32
    slack). eps_init, theta (eps divisor per phase, > 1), max_rounds: traced, changing them does
    not recompile. init_prices [N] (cost units): warm start. fallback: on hitting max_rounds,
    solve by `hungarian` instead (converged then reports True, info['fallback_used']).
    detect_degenerate: when the top-K answer of the goal-averaged cost is already certified
    within tolerance (rows equal up to a constant), return it without bidding.

    info: rounds, reverse_rounds, phases, eps_final (cost units), degenerate, fallback_used,
    n_invalid (NaN/-inf entries, treated as forbidden), n_forbidden (+inf), scale, prices [N].
    iterations = info['rounds'], max_iterations = max_rounds; capped: the round (or phase)
    count reached max_rounds (with fallback the Hungarian answer is returned then).
    sparse, unroll: static speed knobs, same answer (see `auction_solve`).
    Concrete parameters are checked (ValueError naming the value): tolerance >= 0, eps_init > 0,
    theta > 1, all finite, max_rounds >= 1.
    """
    _core.check_shape(cost)
    _core.check_values(cost, validate)
    check_params(tolerance=tolerance, eps_init=eps_init, theta=theta, max_rounds=max_rounds)
    cost = _core.as_cost(cost)
    if init_prices is not None:
        init_prices = jnp.asarray(init_prices, jnp.float32)
    return _auction_impl(cost, tolerance, eps_init, theta, max_rounds, init_prices,
                         fallback=fallback, detect_degenerate=detect_degenerate,
                         warm_topk=warm_topk, sparse=sparse, unroll=unroll)
