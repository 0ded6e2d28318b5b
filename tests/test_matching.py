"""outpace_jax.matching against scipy (float64) and brute force.

Compiles dominate on CPU, so most checks share a few shapes (12x40 above all); bigger sizes
are @slow.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.optimize import linear_sum_assignment

from outpace_jax import matching as M
from outpace_jax.matching import auction as auction_mod
from outpace_jax.matching import sinkhorn as sinkhorn_mod

K, N = 12, 40
FAMILIES = ["uniform", "euclid2", "euclid3", "int_ties", "constant", "goal_indep",
            "goal_indep_noise", "duplicated", "low_rank", "heavy_tail", "offset"]


def make(family: str, k: int, n: int, seed: int = 0) -> np.ndarray:
    """Instance families, float32 [k, n]."""
    rng = np.random.default_rng(seed)
    if family == "uniform":
        c = rng.random((k, n))
    elif family in ("euclid2", "euclid3"):
        d = 2 if family == "euclid2" else 3
        g, x = rng.random((k, d)), rng.random((n, d))
        c = np.linalg.norm(g[:, None, :] - x[None, :, :], axis=-1)
    elif family == "int_ties":
        c = rng.integers(0, 4, (k, n))
    elif family == "constant":
        c = np.full((k, n), 3.0)
    elif family == "goal_indep":
        c = rng.random((k, 1)) * 5.0 + rng.random((1, n))
    elif family == "goal_indep_noise":
        c = rng.random((k, 1)) * 5.0 + rng.random((1, n)) + 1e-5 * rng.random((k, n))
    elif family == "duplicated":
        base = rng.random((k, max(k, n // 3)))
        c = base[:, rng.integers(0, base.shape[1], n)]
        c[:, :k] = base[:, :k]  # keep the problem's optimum well defined but tied
    elif family == "low_rank":
        c = rng.random((k, 2)) @ rng.random((2, n))
    elif family == "heavy_tail":
        c = rng.standard_cauchy((k, n))
    elif family == "offset":
        c = 1e4 + rng.random((k, n))
    else:
        raise ValueError(family)
    return np.asarray(c, np.float32)


def oracle(c: np.ndarray) -> float:
    c64 = np.asarray(c, np.float64)
    r, j = linear_sum_assignment(c64)
    return float(c64[r, j].sum())


def value(c: np.ndarray, cols) -> float:
    cols = np.asarray(cols)
    return float(np.asarray(c, np.float64)[np.arange(c.shape[0]), cols].sum())


def check_valid(res, k, n):
    cols = np.asarray(res.cols)
    assert cols.shape == (k,) and cols.dtype == np.int32
    assert cols.min() >= 0 and cols.max() < n
    assert len(set(cols.tolist())) == k


def slack(c, res):
    """Float allowance for comparing a float64 gap with a float32 certificate."""
    return 1e-9 * float(np.abs(np.asarray(c, np.float64)).sum() + 1.0)


def check_certified(c, res, tight=True):
    """gap <= gap_bound, and (auction) gap_bound <= K eps_final + float32 slack."""
    k, n = c.shape
    check_valid(res, k, n)
    gap = value(c, res.cols) - oracle(c)
    bound = float(res.gap_bound)
    assert gap >= -slack(c, res)
    assert gap <= bound + slack(c, res), (gap, bound)
    if tight:
        scale = float(res.info["scale"])
        eps_final = float(res.info["eps_final"])
        assert bound <= k * eps_final + 8 * k * scale * 2.0**-23 + slack(c, res), (
            bound, k * eps_final)
        # Independent of every number the solver reports: the gap to scipy's optimum is within
        # the default tolerance (1e-4) of the row-shifted cost range, computed here from c.
        assert gap <= independent_tolerance(c), (gap, independent_tolerance(c))
    return gap, bound


def independent_tolerance(c: np.ndarray, tol: float = 1e-4) -> float:
    """tol x (range of c after subtracting each row's minimum) plus float32 rounding of the sum:
    an upper bound on the auction's scale R (R <= that range), from c alone."""
    c64 = np.asarray(c, np.float64)
    spread = float(np.max(c64 - c64.min(axis=1, keepdims=True)))
    return tol * spread * 1.01 + 16 * c.shape[0] * 2.0**-23 * (np.abs(c64).max() + 1.0)


@pytest.mark.parametrize("family", FAMILIES)
def test_auction_families(family):
    c = make(family, K, N, seed=FAMILIES.index(family))
    res = M.assign(c, "auction")
    assert bool(res.converged)
    check_certified(c, res)
    np.testing.assert_allclose(float(res.total_cost), value(c, res.cols), rtol=1e-5)


@pytest.mark.parametrize("family", ["constant", "goal_indep"])
def test_degenerate_detected_as_top_k(family):
    c = make(family, K, N)
    res = M.assign_auction(c)
    assert bool(res.info["degenerate"]) and int(res.info["rounds"]) == 0
    check_certified(c, res)


@pytest.mark.parametrize("family", FAMILIES)
def test_hungarian_exact(family):
    c = make(family, K, N, seed=FAMILIES.index(family))
    res = M.assign(c, "hungarian")
    check_valid(res, K, N)
    gap = value(c, res.cols) - oracle(c)
    scale = float(np.ptp(c)) + 1e-30
    assert gap <= 1e-6 * K * scale + slack(c, res)
    assert float(res.gap_bound) == 0.0


@pytest.mark.parametrize("family", ["uniform", "int_ties", "heavy_tail"])
def test_scipy_backend_is_the_oracle(family):
    c = make(family, K, N, seed=3)
    res = M.assign(c, "scipy")
    check_valid(res, K, N)
    assert value(c, res.cols) == pytest.approx(oracle(c), rel=1e-12, abs=1e-9)


@pytest.mark.parametrize("shape", [(1, 1), (1, 9), (16, 16)])
def test_edge_shapes(shape):
    k, n = shape
    for seed in range(2):
        c = make("uniform", k, n, seed)
        res = M.assign_auction(c)
        check_certified(c, res)
        assert bool(res.converged)


def test_200x2000_against_scipy():
    c = make("uniform", 200, 2000, seed=7)
    res = M.assign_auction(c)
    gap, _ = check_certified(c, res)
    assert gap <= 1e-4 * float(np.ptp(c))


# ----- invariances ---------------------------------------------------------------------------


def test_invariances():
    c = make("uniform", K, N, seed=11)
    base = M.assign_auction(c)
    rng = np.random.default_rng(0)
    # Power-of-two scaling is exact in float32: the very same answer.
    scaled = M.assign_auction(c * np.float32(8.0))
    np.testing.assert_array_equal(np.asarray(scaled.cols), np.asarray(base.cols))
    # Any scale, row offsets, permutations: still certified on the transformed problem.
    for c2 in (c * np.float32(3.7),
               c + rng.uniform(-100, 100, (K, 1)).astype(np.float32)):
        check_certified(c2, M.assign_auction(c2), tight=False)
    pr, pc = rng.permutation(K), rng.permutation(N)
    cp = c[pr][:, pc]
    res = M.assign_auction(cp)
    check_certified(cp, res)
    assert value(cp, res.cols) == pytest.approx(value(c, base.cols),
                                                abs=float(base.gap_bound + res.gap_bound) + 1e-6)


# ----- brute force -----------------------------------------------------------------------------


def brute(c: np.ndarray) -> float:
    k, n = c.shape
    c64 = np.asarray(c, np.float64)
    return min(c64[np.arange(k), list(p)].sum() for p in itertools.permutations(range(n), k))


def pad6(c: np.ndarray) -> np.ndarray:
    """Embed a k x n problem (k <= n <= 6) in 6 x 6 with the same optimum: pad columns are
    forbidden for real goals; dummy goals cost 0 anywhere and absorb the unused candidates."""
    k, n = c.shape
    out = np.zeros((6, 6), np.float32)
    out[:k, :n] = c
    out[:k, n:] = np.inf
    return out


@st.composite
def small_problem(draw):
    k = draw(st.integers(1, 6))
    n = draw(st.integers(k, 6))
    ints = draw(st.booleans())
    elems = (st.integers(-3, 3).map(float) if ints
             else st.floats(-10, 10, allow_nan=False, width=32))
    vals = draw(st.lists(elems, min_size=k * n, max_size=k * n))
    return np.asarray(vals, np.float32).reshape(k, n)


@settings(max_examples=40, deadline=None)
@given(small_problem())
def test_brute_force(c):
    k, n = c.shape
    opt = brute(c)
    padded = pad6(c)
    for method in ("auction", "hungarian"):
        res = M.assign(padded, method)
        cols = np.asarray(res.cols)
        assert len(set(cols.tolist())) == 6
        assert np.all(cols[:k] < n)
        gap = value(c, cols[:k]) - opt
        assert gap <= float(res.gap_bound) + 1e-5 * (np.abs(c).sum() + 1)
        if method == "auction":
            assert float(res.gap_bound) <= 1e-4 * float(res.info["scale"]) * 1.01 + 1e-5
        # and against the optimum directly, whatever the solver reports
        assert gap <= independent_tolerance(c) + 1e-5 * (np.abs(c).sum() + 1), (method, gap)


def test_brute_force_raw_shape():
    for seed in range(5):
        c = make("int_ties" if seed % 2 else "uniform", 3, 5, seed)
        res = M.assign_auction(c)
        assert value(c, res.cols) - brute(c) <= float(res.gap_bound) + 1e-6


# ----- every method terminates on every shape ---------------------------------------------


@st.composite
def raw_small_problem(draw):
    """Unpadded k x n (1 <= k <= n <= 3: K = 1 and K = N included) with ties, constant rows
    or an all-constant matrix."""
    k = draw(st.integers(1, 3))
    n = draw(st.integers(k, 3))
    kind = draw(st.sampled_from(["float", "ties", "const_rows", "const"]))
    if kind == "const":
        return np.full((k, n), draw(st.sampled_from([0.0, 0.5, -2.0])), np.float32)
    elems = (st.integers(-2, 2).map(float) if kind == "ties"
             else st.floats(-10, 10, allow_nan=False, width=32))
    c = np.asarray(draw(st.lists(elems, min_size=k * n, max_size=k * n)), np.float32)
    c = c.reshape(k, n)
    if kind == "const_rows":
        rows = draw(st.lists(st.booleans(), min_size=k, max_size=k))
        c[np.asarray(rows)] = c[np.asarray(rows), :1]
    return c


@settings(max_examples=30, deadline=None)
@given(raw_small_problem())
@example(np.array([[0.5]], np.float32))
@example(np.array([[1.0, 1.0, 1.0]], np.float32))
@example(np.array([[2.0, 2.0], [2.0, 2.0]], np.float32))
def test_every_method_terminates_and_is_optimal_on_small_shapes(c):
    k, n = c.shape
    opt = oracle(c)
    for method in M.METHODS:
        res = M.assign(c, method)
        check_valid(res, k, n)
        assert bool(res.converged) and not bool(res.capped), (method, res.report())
        assert 0 <= int(res.iterations) <= int(res.max_iterations), method
        gap = value(c, res.cols) - opt
        assert gap <= independent_tolerance(c) + 1e-6 * (np.abs(c).sum() + 1), (method, gap)
        np.testing.assert_allclose(float(res.total_cost), value(c, res.cols), rtol=1e-5,
                                   atol=1e-5)


def test_caps_are_reported():
    c = make("uniform", K, N, seed=4)
    res = M.assign(c, "sinkhorn", max_iterations=1, rounding="greedy")
    assert bool(res.capped) and not bool(res.converged)
    assert int(res.max_iterations) == 1 and int(res.iterations) >= 1
    assert "hit its iteration cap" in res.report() and "NOT converged" in res.report()
    check_valid(res, K, N)
    assert value(c, res.cols) - oracle(c) <= float(res.gap_bound) + 1e-6
    res = M.assign(c, "auction", max_rounds=1, fallback=False)
    assert bool(res.capped) and int(res.iterations) == 1 and int(res.max_iterations) == 1
    assert "hit its iteration cap (1 of at most 1)" in res.report()
    res = M.assign(c, "auction", max_rounds=1)
    assert bool(res.capped) and bool(res.converged) and "fallback" in res.report()
    res = M.assign(c, "auction")
    assert not bool(res.capped) and "stopped after" in res.report()


def test_auction_terminates_with_traced_bad_parameters():
    """theta = 1 never shrinks eps and a NaN eps never reaches eps_final: values that cannot
    be checked under jit still end (the phase count is capped by max_rounds too)."""
    c = make("uniform", K, N, seed=8)
    solve = jax.jit(lambda c, th, e0: M.assign(c, "auction", theta=th, eps_init=e0,
                                              max_rounds=50, fallback=False))
    for theta, eps0 in ((1.0, 0.2), (5.0, float("nan"))):
        res = solve(c, theta, eps0)
        check_valid(res, K, N)
        assert int(res.info["phases"]) <= 50 and int(res.iterations) <= 50
        assert value(c, res.cols) - oracle(c) <= float(res.gap_bound) + 1e-6


def test_bad_parameters_named():
    c = make("uniform", 3, 5)
    for kw, name in ((dict(theta=1.0), "theta"), (dict(eps_init=0.0), "eps_init"),
                     (dict(max_rounds=0), "max_rounds"), (dict(tolerance=float("nan")),
                                                           "tolerance")):
        with pytest.raises(ValueError, match=f"{name}="):
            M.assign(c, "auction", **kw)
    with pytest.raises(ValueError, match="max_iterations=0"):
        M.assign(c, "sinkhorn", max_iterations=0)
    with pytest.raises(ValueError, match="max_rounds=-1"):
        M.assign(c, "sinkhorn", max_rounds=-1)


# ----- jit / vmap / recompiles ---------------------------------------------------------------


def test_vmap_equals_loop():
    batch = np.stack([make(f, K, N, s) for s, f in
                      enumerate(["uniform", "euclid2", "goal_indep", "int_ties"])])
    out = jax.vmap(lambda c: M.assign(c, "auction"))(batch)
    for b in range(batch.shape[0]):
        one = M.assign_auction(batch[b])
        np.testing.assert_array_equal(np.asarray(out.cols[b]), np.asarray(one.cols))
        assert float(out.total_cost[b]) == pytest.approx(float(one.total_cost), rel=1e-6)
        assert float(out.gap_bound[b]) == pytest.approx(float(one.gap_bound), rel=1e-4,
                                                        abs=1e-7)


def test_unrolled_and_dense_rounds_give_the_same_answer():
    """unroll / sparse are speed knobs: every extra round in a trip is a no-op, so prices,
    assignment and round counts are bit-identical (vmapped, so reverse rounds run too)."""
    batch = np.stack([make(f, K, N, s) for s, f in enumerate(["uniform", "int_ties"])])
    ref = jax.vmap(lambda c: M.assign(c, "auction"))(batch)
    out = jax.vmap(lambda c: M.assign(c, "auction", sparse=0, unroll=3))(batch)
    np.testing.assert_array_equal(np.asarray(out.cols), np.asarray(ref.cols))
    np.testing.assert_array_equal(np.asarray(out.info["prices"]), np.asarray(ref.info["prices"]))
    np.testing.assert_array_equal(np.asarray(out.info["rounds"]), np.asarray(ref.info["rounds"]))
    assert int(np.max(ref.info["reverse_rounds"])) > 0  # the reverse loop was exercised
    with pytest.raises(ValueError, match="unroll"):
        M.assign_auction(batch[0], unroll=0)


def test_vmap_over_hyperparameters():
    c = make("uniform", K, N, seed=6)
    tols = jnp.asarray([1e-2, 1e-4])
    out = jax.vmap(lambda t: M.assign(c, "auction", tolerance=t, eps_init=0.5 * t + 0.1))(tols)
    for b in range(2):
        one = M.assign_auction(c, tolerance=float(tols[b]), eps_init=0.5 * float(tols[b]) + 0.1)
        np.testing.assert_array_equal(np.asarray(out.cols[b]), np.asarray(one.cols))
        assert value(c, out.cols[b]) - oracle(c) <= float(out.gap_bound[b]) + 1e-6


def test_changing_eps_does_not_recompile():
    c = make("uniform", K, N, seed=5)
    M.assign_auction(c)
    before = auction_mod._auction_impl._cache_size()
    for tol, eps0, theta, cap in [(1e-3, 0.1, 4.0, 500), (1e-5, 0.3, 7.0, 10_000)]:
        res = M.assign_auction(c, tolerance=tol, eps_init=eps0, theta=theta, max_rounds=cap)
        check_certified(c, res, tight=False)
    assert auction_mod._auction_impl._cache_size() == before

    traces = []

    @jax.jit
    def solve(c, tol):
        traces.append(1)
        return M.assign(c, "auction", tolerance=tol).gap_bound

    b1, b2 = solve(c, 1e-2), solve(c, 1e-5)
    assert len(traces) == 1
    assert float(b2) <= float(b1) + 1e-7


def test_round_cap():
    c = make("uniform", K, N, seed=2)
    res = M.assign_auction(c, max_rounds=1)
    assert bool(res.info["fallback_used"]) and bool(res.converged)
    assert value(c, res.cols) - oracle(c) <= 1e-6 * K
    res = M.assign_auction(c, max_rounds=1, fallback=False)
    assert not bool(res.converged)
    check_valid(res, K, N)
    assert value(c, res.cols) - oracle(c) <= float(res.gap_bound) + 1e-6


# ----- bad input ---------------------------------------------------------------------------------


def test_bad_input():
    c = make("uniform", K, N)
    with pytest.raises(ValueError, match=r"K=5.*N=3"):
        M.assign(np.zeros((5, 3), np.float32))
    with pytest.raises(ValueError, match="matrix"):
        M.assign(np.zeros(4, np.float32))
    with pytest.raises(ValueError, match="method"):
        M.assign(c, "simplex")
    for bad in (np.nan, -np.inf):
        cb = c.copy()
        cb[2, 3] = bad
        for method in M.METHODS:
            with pytest.raises(ValueError, match=r"NaN/-inf.*\(2, 3\)"):
                M.assign(cb, method)


def test_invalid_entries_in_graph_and_forbidden():
    c = make("uniform", K, N, seed=9)
    cb = c.copy()
    r, j = linear_sum_assignment(c.astype(np.float64))
    cb[r[0], j[0]] = np.nan  # the optimum's pair becomes invalid
    cb[r[1], j[1]] = np.inf  # ... and forbidden
    res = M.assign_auction(cb, validate=False)
    assert int(res.info["n_invalid"]) == 1 and int(res.info["n_forbidden"]) == 1
    cols = np.asarray(res.cols)
    assert cols[r[0]] != j[0] and cols[r[1]] != j[1]
    finite = np.where(np.isfinite(cb), cb, 1e6)
    check_certified(finite, res, tight=False)
    res_h = M.assign_hungarian(cb, validate=False)
    assert value(finite, res_h.cols) == pytest.approx(oracle(finite), abs=1e-5)


def test_unavoidable_forbidden_pairs_keep_real_costs_precise():
    # Only K - 1 finite candidates: one goal must take a forbidden pair; the rest must still
    # be matched optimally on the real costs.
    c = make("uniform", K, N, seed=12)
    c[:, K - 1:] = np.inf
    penal = np.where(np.isfinite(c), c, 1e3).astype(np.float32)
    for method in ("auction", "hungarian", "scipy"):
        res = M.assign(c, method)
        check_valid(res, K, N)
        cols = np.asarray(res.cols)
        assert np.sum(cols >= K - 1) == 1 and not np.isfinite(float(res.total_cost))
        assert value(penal, cols) - oracle(penal) <= 1e-4 * K


# ----- sinkhorn ----------------------------------------------------------------------------------


@pytest.mark.parametrize("family", ["euclid2", "euclid3"])
def test_sinkhorn_rounding_certified(family):
    c = make(family, K, N, seed=4)
    res = M.assign(c, "sinkhorn", epsilon=0.01)
    check_valid(res, K, N)
    info = res.info
    opt = oracle(c)
    plan = np.asarray(info["plan"])
    assert plan.shape == (K, N)
    np.testing.assert_allclose(plan.sum(1), 1.0, atol=5e-2)
    assert bool(info["sinkhorn_converged"])
    g_gap = value(c, info["greedy_cols"]) - opt
    a_gap = value(c, info["auction_cols"]) - opt
    assert g_gap <= float(info["greedy_gap_bound"]) + 1e-6
    assert a_gap <= float(info["auction_gap_bound"]) + 1e-6
    scale = float(np.ptp(c))
    assert g_gap <= 0.05 * scale  # greedy rounding stays close on Euclidean instances
    assert float(info["auction_gap_bound"]) <= 2e-4 * scale
    assert value(c, res.cols) - opt <= float(res.gap_bound) + 1e-6
    # A different epsilon does not recompile.
    before = sinkhorn_mod._sinkhorn_impl._cache_size()
    M.assign(c, "sinkhorn", epsilon=0.03, threshold=3e-2)
    assert sinkhorn_mod._sinkhorn_impl._cache_size() == before


# ----- trajectories -----------------------------------------------------------------------------


def test_match_trajectories():
    rng = np.random.default_rng(3)
    t, s = N, 5
    goals = rng.random((K, 2)).astype(np.float32)
    states = rng.random((t, s, 2)).astype(np.float32)
    valid = rng.random((t, s)) < 0.8
    valid[0] = False  # an empty trajectory slot
    w = lambda x, g: jnp.linalg.norm(x - g)
    out = M.match_trajectories(goals, states, w, valid=jnp.asarray(valid))
    d = np.linalg.norm(states[None] - goals[:, None, None], axis=-1)  # [K, T, S]
    d = np.where(valid[None], d, np.inf)
    c = d.min(-1)
    assert not np.any(np.asarray(out.traj) == 0)
    finite = np.where(np.isfinite(c), c, 1e3).astype(np.float32)
    check_certified(finite, out.assignment, tight=False)
    best = d.argmin(-1)[np.arange(K), np.asarray(out.traj)]
    np.testing.assert_array_equal(np.asarray(out.state), best)
    np.testing.assert_array_equal(np.asarray(out.states),
                                  states[np.asarray(out.traj), best])


# ----- slow ------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("family", ["uniform", "euclid2", "goal_indep_noise", "low_rank",
                                    "int_ties", "duplicated", "goal_indep"])
def test_slow_200x2000(family):
    c = make(family, 200, 2000, seed=1)
    res = M.assign_auction(c)
    assert bool(res.converged)
    gap, _ = check_certified(c, res)
    assert gap <= 1e-4 * float(np.ptp(c))


@pytest.mark.slow
def test_slow_1024x8192():
    c = make("uniform", 1024, 8192, seed=1)
    res = M.assign_auction(c)
    assert bool(res.converged)
    gap, bound = check_certified(c, res)
    assert gap <= 1e-4 * float(np.ptp(c))


@pytest.mark.slow
def test_slow_sinkhorn_200x2000():
    c = make("euclid2", 200, 2000, seed=1)
    res = M.assign_sinkhorn(c, epsilon=0.005)
    opt = oracle(c)
    assert value(c, res.cols) - opt <= float(res.gap_bound) + 1e-5
    assert value(c, res.info["greedy_cols"]) - opt <= float(res.info["greedy_gap_bound"]) + 1e-5
