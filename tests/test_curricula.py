"""Swappable curricula (`outpace_jax.curricula`): OUTPACE's numbers unchanged by the protocol,
the baselines' config defaults and schedule, valid goals, jit/vmap safety, and each method's
goal movement against independent references (numpy loops, scipy's assignment)."""

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

import envs_mjx
from outpace_jax import curricula, curriculum, potential, sac
from outpace_jax.config import ENV_CONSTANTS, resolve
from outpace_jax.curricula import currot, hgg, uniform
from outpace_jax.trainer import Program, Runner, schedule
from tests.test_trainer import TINY


def _outpace_propose_before(prog, state):
    """`Program.propose` as it was before the curriculum protocol (verbatim, self → prog)."""
    cfg = prog.config
    rng, k1, k2 = jax.random.split(state.rng, 3)
    states = curriculum.candidate_states(state.pool, prog.candidate_stride)  # [P, S, G]
    P, S, G = states.shape
    flat = states.reshape(P * S, G)
    goals_plus = state.outcomes[
        jax.random.choice(k1, state.outcomes.shape[0], (cfg.num_goals,), replace=False)]
    p_all = prog.p_cnml(state, jnp.concatenate([flat, goals_plus], axis=0), k2)
    p_cand, p_goals = p_all[: P * S], p_all[P * S:]
    start = jnp.broadcast_to(state.pool.ag[:, :1], (P, S, G)).reshape(P * S, G)
    scaled = prog.scale_goal(flat)
    v = -potential.value(state.potential, prog.scale_goal(start), scaled)
    if cfg.cost_form != "official":
        v = v + potential.value(state.potential, scaled, scaled)
    cost = curriculum.goal_costs(p_cand, v, p_goals, state.hp.L, cost=cfg.cost,
                                 form=cfg.cost_form,
                                 f_scale=prog.c.max_dis * (1.0 - state.hp.gamma),
                                 c=state.hp.guidance_c)
    goals, total = curriculum.propose_goals(cost.reshape(cfg.num_goals, P, S), states,
                                            state.pool.valid, cfg.matcher)
    any_valid = jnp.any(state.pool.valid)
    goals = jnp.where(any_valid, goals, state.goals)
    total = jnp.where(any_valid, total, 0.0)
    return state.replace(goals=goals, rng=rng), {"curriculum/cost": total}


@pytest.mark.slow
def test_outpace_goals_unchanged():
    """The default curriculum gives the goals of the code before the protocol: at every
    proposal of rounds 0–2 (TINY, seed 0) the same goals and cost, bit for bit, as the old
    `Program.propose` on the same state. (Goals recorded on one CPU are no reference for
    another: a different vector unit changes the rounding of the training before the
    proposal, and the matching then picks other states.)"""
    runner = Runner(Program(TINY))
    prog = runner.program
    old = jax.jit(lambda s: _outpace_propose_before(prog, s))
    state = runner.init(jax.random.PRNGKey(0), prog.default_hparams())
    np.testing.assert_array_equal(np.asarray(state.goals),
                                  np.asarray(Program(TINY).init(jax.random.PRNGKey(0),
                                                                prog.default_hparams()).goals))
    proposals = 0
    for r in range(3):
        plan = schedule(TINY, r)
        want = None
        if plan.propose:
            want = jax.device_get(old(jax.device_put(jax.device_get(state))))
        state, m = runner.train_round(state, plan)
        if want is not None:
            proposals += 1
            np.testing.assert_array_equal(np.asarray(state.goals), want[0].goals)
            np.testing.assert_array_equal(np.asarray(m["curriculum/cost"]),
                                          want[1]["curriculum/cost"])
    assert proposals >= 2
    assert int(state.pool.valid.sum()) > 0 and plan.propose


# ---- config, schedule ------------------------------------------------------------------------
def test_reward_and_schedule_follow_the_curriculum():
    assert resolve(TINY).reward == "potential"
    for name in ("none", "uniform", "hgg", "currot"):
        config = dataclasses.replace(TINY, curriculum=name)
        assert resolve(config).reward == "sparse"
        plans = [schedule(config, r) for r in range(4)]
        assert all(p.f_steps == 0 and p.cnml_epochs == 0 for p in plans), name
        assert any(p.propose for p in plans) == (name != "none")
        assert any(p.sac_updates for p in plans)
    base = [schedule(TINY, r) for r in range(4)]
    assert sum(p.f_steps for p in base) > 0 and sum(p.cnml_epochs for p in base) > 0
    # the shaped reward needs f_φ, whatever the curriculum; meta-NML only OUTPACE
    shaped = dataclasses.replace(TINY, curriculum="hgg", reward="potential")
    assert resolve(shaped).reward == "potential"
    plans = [schedule(shaped, r) for r in range(4)]
    assert [p.f_steps for p in plans] == [p.f_steps for p in base]
    assert all(p.cnml_epochs == 0 for p in plans)


@pytest.mark.parametrize("field,value", [("curriculum", "no_such_curriculum"),
                                         ("currot_delta", 0.0), ("currot_particles", 0),
                                         ("hgg_L", 0.0),
                                         ("hgg_c", -1.0), ("currot_epsilon", -0.5)])
def test_bad_curriculum_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(TINY, **{field: value})
    with pytest.raises(ValueError, match="no_such_curriculum"):
        curricula.get("no_such_curriculum")


# ---- shared states ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def base_states():
    """Two fresh TINY states (seeds 0, 1), their pools filled with random walks from the
    start, 6 of 8 slots valid."""
    prog = Program(TINY)
    init = jax.jit(prog.init)
    out = []
    for seed in (0, 1):
        state = init(jax.random.PRNGKey(seed), prog.default_hparams())
        steps = 0.2 * jax.random.normal(jax.random.PRNGKey(10 + seed), (8, prog.T, 2))
        ag = jnp.concatenate([jnp.zeros((8, 1, 2)), jnp.cumsum(steps, axis=1)], axis=1)
        pool = state.pool.replace(ag=ag, valid=jnp.arange(8) < 6)
        out.append(jax.device_get(state.replace(pool=pool)))
    return out


def with_curriculum(state, name, seed=0, reward=None, **config):
    """(program, state): `state` with the curriculum `name`'s own init (same structure
    elsewhere: the curriculum only changes `curriculum_state` and `goals`); reward: the
    config's `reward` (None: the curriculum's default); config: more TrainConfig fields."""
    prog = Program(dataclasses.replace(TINY, curriculum=name, reward=reward, **config))
    cs, goals = prog.curriculum.init(prog, jax.random.PRNGKey(100 + seed), state.goals)
    return prog, state.replace(curriculum_state=cs, goals=goals)


def stack(states):
    return jax.tree.map(lambda *x: jnp.stack(x), *states)


@pytest.mark.parametrize("name", ["uniform", "hgg", "currot"])
def test_propose_vmap_equals_each_seed(base_states, name):
    pairs = [with_curriculum(s, name, i) for i, s in enumerate(base_states)]
    prog = pairs[0][0]
    if prog.curriculum.observes:  # give the observers something of their own to use
        ep = lambda s: curricula.Episodes(  # noqa: E731
            goal=s.goals, success=jnp.arange(4) % 2 == 0,
            obs=jnp.ones((4, prog.T + 1, prog.O)) * s.goals[0, 0], ag=s.pool.ag[:4],
            slot=jnp.arange(4, dtype=jnp.int32), steps=jnp.full((4,), prog.T, jnp.int32))
        pairs = [(p, prog.curriculum.observe(p, s, ep(s))) for p, s in pairs]
    states = [s for _, s in pairs]
    one = jax.jit(prog.propose)
    alone = [jax.device_get(one(s)) for s in states]
    batched = jax.device_get(jax.jit(jax.vmap(prog.propose))(stack(states)))
    for i, (s_i, m_i) in enumerate(alone):
        for a, b in zip(jax.tree.leaves((s_i.goals, s_i.curriculum_state, m_i)),
                        jax.tree.leaves(jax.tree.map(lambda x: x[i],
                                                     (batched[0].goals,
                                                      batched[0].curriculum_state,
                                                      batched[1]))), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    lo, hi = (np.asarray(b) for b in uniform.goal_box(prog))
    for s_i, _ in alone:
        assert np.all((s_i.goals >= lo - 1e-6) & (s_i.goals <= hi + 1e-6))
    assert not np.array_equal(alone[0][0].goals, alone[1][0].goals)


def test_outpace_propose_unchanged(base_states):
    """The default curriculum's proposal is the old `Program.propose`, bit for bit, on a state
    with a filled pool (the fast check; the 3-round one above is marked slow)."""
    prog = Program(TINY)
    state = jax.device_put(base_states[1])
    want_state, want_m = jax.jit(lambda s: _outpace_propose_before(prog, s))(state)
    got_state, got_m = jax.jit(prog.propose)(state)
    np.testing.assert_array_equal(np.asarray(got_state.goals), np.asarray(want_state.goals))
    np.testing.assert_array_equal(np.asarray(got_state.rng), np.asarray(want_state.rng))
    np.testing.assert_array_equal(np.asarray(got_m["curriculum/cost"]),
                                  np.asarray(want_m["curriculum/cost"]))
    assert not np.array_equal(np.asarray(got_state.goals), np.asarray(state.goals))


@pytest.mark.parametrize("form", ["paper", "official"])
def test_outpace_diagnostics_describe_the_matched_states(base_states, form):
    """The proposal's diagnostics against numpy on the same pool: the pool's size, its
    candidates' nearest approach to the final goal, and p and v of the states the goals were
    taken from (found by searching the candidates for each goal) against the valid maxima;
    p and v recomputed as the proposal computes them (same keys). v is the cost form's (raw
    −f(ag₀, s) in the official form) and, logged in every form, anchored at f(s, s)."""
    prog = Program(dataclasses.replace(TINY, cost_form=form))
    state = jax.device_put(base_states[1])
    got_state, m = jax.jit(prog.propose)(state)
    m = jax.device_get(m)
    ag, valid = np.asarray(state.pool.ag, np.float64), np.asarray(state.pool.valid)
    T = prog.T
    idx = list(range(T // 2, T + 1, prog.candidate_stride))
    idx += [] if idx[-1] == T else [T]
    cand = ag[:, idx]  # [P, S, G]
    final = np.asarray(prog.env.final_goal, np.float64)
    dist = np.linalg.norm(cand - final, axis=-1)
    assert m["curriculum/pool_size"] == valid.sum() == 6
    np.testing.assert_allclose(m["curriculum/pool_to_final_min"], dist[valid].min(), rtol=1e-5)

    _, k1, k2 = jax.random.split(state.rng, 3)
    flat = jnp.asarray(cand.reshape(-1, cand.shape[-1]), jnp.float32)
    goals_plus = state.outcomes[
        jax.random.choice(k1, state.outcomes.shape[0], (prog.config.num_goals,), replace=False)]
    p = np.asarray(prog.p_cnml(state, jnp.concatenate([flat, goals_plus]), k2))[: len(flat)]
    start = jnp.broadcast_to(state.pool.ag[:, :1], cand.shape).reshape(flat.shape)
    raw = np.asarray(-potential.value(state.potential, prog.scale_goal(start),
                                      prog.scale_goal(flat)))
    anchored = raw + np.asarray(potential.value(state.potential, prog.scale_goal(flat),
                                                prog.scale_goal(flat)))
    v = raw if form == "official" else anchored
    p, v, anchored = (x.reshape(dist.shape) for x in (p, v, anchored))
    assert not np.allclose(raw, anchored.ravel(), rtol=1e-3)  # the two forms' v differ here
    where = []
    for g in np.asarray(got_state.goals, np.float64):
        hit = np.argwhere(np.all(np.abs(cand - g) < 1e-6, axis=-1) & valid[:, None])
        assert len(hit), f"goal {g} is no valid candidate"
        where.append(hit[0])
    pk, sk = np.asarray(where).T
    np.testing.assert_allclose(m["curriculum/goal_p"], p[pk, sk].mean(), rtol=1e-5)
    np.testing.assert_allclose(m["curriculum/goal_v"], v[pk, sk].mean(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(m["curriculum/goal_v_anchored"], anchored[pk, sk].mean(),
                               rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(m["curriculum/candidate_p_max"], p[valid].max(), rtol=1e-5)
    np.testing.assert_allclose(m["curriculum/candidate_p_min"], p[valid].min(), rtol=1e-5)
    np.testing.assert_allclose(m["curriculum/candidate_v_max"], v[valid].max(), rtol=1e-5)
    np.testing.assert_allclose(m["curriculum/candidate_v_anchored_max"], anchored[valid].max(),
                               rtol=1e-5)
    # An empty pool: the old goals stay and every diagnostic is 0 (finite: a sweep would mark
    # a non-finite metric as a failed member).
    empty = state.replace(pool=state.pool.replace(valid=jnp.zeros_like(state.pool.valid)))
    kept, m0 = jax.device_get(jax.jit(prog.propose)(empty))
    np.testing.assert_array_equal(kept.goals, np.asarray(state.goals))
    assert {k: float(v) for k, v in m0.items() if k != "curriculum/cost"} == dict.fromkeys(
        ["curriculum/pool_size", "curriculum/pool_to_final_min", "curriculum/goal_p",
         "curriculum/candidate_p_max", "curriculum/candidate_p_min", "curriculum/goal_v",
         "curriculum/candidate_v_max", "curriculum/goal_v_anchored",
         "curriculum/candidate_v_anchored_max"], 0.0)


# ---- none ------------------------------------------------------------------------------------
def test_none_collects_on_the_final_goal(base_states):
    prog, state = with_curriculum(base_states[0], "none")
    final = np.asarray(prog.env.final_goal)
    np.testing.assert_array_equal(np.asarray(state.goals), np.tile(final, (TINY.num_goals, 1)))
    n0 = int(state.main.size)
    state, _ = jax.jit(lambda s: prog.collect(s, True))(state)
    goals = np.asarray(state.main.goal)[n0:int(state.main.size)]
    assert goals.shape[0] > 0
    np.testing.assert_array_equal(goals, np.broadcast_to(final, goals.shape))


# ---- uniform ---------------------------------------------------------------------------------
def _free_numpy(layout, xy, margin):
    """Free-space test by a loop over the wall cells (independent of `MazeLayout.is_free`)."""
    ex0, ey0, ex1, ey1 = layout.extent
    out = (xy[:, 0] >= ex0) & (xy[:, 0] <= ex1) & (xy[:, 1] >= ey0) & (xy[:, 1] <= ey1)
    for x0, y0, x1, y1 in np.asarray(layout.wall_cells):
        inside = ((xy[:, 0] >= x0 - margin) & (xy[:, 0] <= x1 + margin)
                  & (xy[:, 1] >= y0 - margin) & (xy[:, 1] <= y1 + margin))
        out &= ~inside
    return out


@pytest.mark.parametrize("env_name", ["PointUMaze", "PointNMaze", "PointSpiralMaze", "AntUMaze"])
def test_uniform_goals_are_free_and_uniform(env_name):
    env = envs_mjx.make(env_name)
    fake = types.SimpleNamespace(env=env, c=ENV_CONSTANTS[env_name])
    layout = env.layout
    lo, hi = uniform.goal_box(fake)
    n = 2000
    goals = np.asarray(jax.jit(lambda k: uniform.sample_free(
        k, n, lo, hi, uniform.free_test(env)))(jax.random.PRNGKey(0)))
    assert goals.shape == (n, 2)
    assert _free_numpy(layout, goals, uniform.FREE_MARGIN).all()
    assert len(np.unique(goals, axis=0)) == n
    # uniform on the free space: the share of each half of the box matches rejection sampling
    rng = np.random.default_rng(0)
    ref = rng.uniform(lo, hi, (200_000, 2))
    ref = ref[_free_numpy(layout, ref, uniform.FREE_MARGIN)]
    for axis in (0, 1):
        mid = 0.5 * (lo[axis] + hi[axis])
        p = np.mean(ref[:, axis] > mid)
        got = np.mean(goals[:, axis] > mid)
        assert abs(got - p) < 4 * np.sqrt(p * (1 - p) / n), (axis, got, p)


def test_uniform_box_keeps_the_goal_clip():
    env = envs_mjx.make("SawyerPegPush")
    fake = types.SimpleNamespace(env=env, c=ENV_CONSTANTS["SawyerPegPush"])
    lo, hi = uniform.goal_box(fake)
    assert uniform.free_test(env) is None
    goals = np.asarray(uniform.sample_free(jax.random.PRNGKey(1), 50, lo, hi, None))
    assert np.all(goals[:, 2] >= np.float32(0.0147)) and np.all(goals[:, 2] <= np.float32(0.0148))
    assert np.all(goals[:, :2] >= np.asarray(env.spec.goal_low[:2], np.float32))
    assert np.all(goals[:, :2] <= np.asarray(env.spec.goal_high[:2], np.float32))
    assert np.all(goals[:, :2] >= np.float32(-0.6)) and np.all(goals[:, :2] <= np.float32(1.0))
    with pytest.raises(ValueError, match="n=0"):
        uniform.sample_free(jax.random.PRNGKey(1), 0, lo, hi, None)


# ---- HGG -------------------------------------------------------------------------------------
def _hand_pool(T, P=8):
    """P trajectories of T+1 states from near the origin: 5 toward the final goal (0, 8) to
    varying extents, 2 away from it, 1 slot empty."""
    t = np.linspace(0.0, 1.0, T + 1)[:, None]
    ends = [(0, 8), (0, 6), (0, 4), (0, 2), (0, 7), (8, 0), (6, -1), (5, 5)]
    starts = [(0.1 * i, -0.05 * i) for i in range(P)]
    ag = np.stack([np.asarray(s) + t * (np.asarray(e) - np.asarray(s))
                   for s, e in zip(starts, ends, strict=True)]).astype(np.float32)
    valid = np.array([True] * 7 + [False])
    return ag, valid


def _hgg_numpy(ag, values, valid, goals_plus, target_start, c, scale):
    """Naive loops: w(k, p) = min_t ‖ag_t − g_k‖ − scale·V_t + c‖ag_0 − s0_k‖, then scipy's
    assignment over the valid trajectories."""
    K, P = goals_plus.shape[0], ag.shape[0]
    w = np.full((K, P), np.inf)
    best = np.zeros((K, P), int)
    for k in range(K):
        for p in range(P):
            if not valid[p]:
                continue
            res = [np.linalg.norm(ag[p, t] - goals_plus[k]) - scale * values[p, t]
                   for t in range(ag.shape[1])]
            best[k, p] = int(np.argmin(res))
            w[k, p] = min(res) + c * np.linalg.norm(ag[p, 0] - target_start[k])
    cols = np.flatnonzero(valid)
    rows, j = linear_sum_assignment(w[:, cols])
    traj = cols[j]
    return ag[traj, best[rows, traj]], w[rows, traj].sum()


def test_hgg_goals_match_numpy_and_scipy():
    T = 20
    ag, valid = _hand_pool(T)
    rng = np.random.default_rng(0)
    values = -rng.uniform(0, 100, (ag.shape[0], T + 1)).astype(np.float32)
    goals_plus = (np.array([0.0, 8.0]) + rng.uniform(-0.5, 0.5, (4, 2))).astype(np.float32)
    target_start = rng.uniform(-0.1, 0.1, (4, 2)).astype(np.float32)
    scale = 8.1 * 0.01 / 5.0
    got, total = jax.jit(lambda *a: hgg.hgg_goals(*a, 3.0, scale))(
        ag, values, valid, goals_plus, target_start)
    want, want_total = _hgg_numpy(ag, values, valid, goals_plus, target_start, 3.0, scale)
    np.testing.assert_allclose(np.asarray(got), want, atol=1e-6)
    np.testing.assert_allclose(float(total), want_total, rtol=1e-5)
    # the goals sit on the trajectories toward G+, at their far ends (V is a small tie-breaker
    # here, its term ≤ 1.6): the 4 longest of them, one each
    toward = {tuple(ag[p, -1]) for p in (0, 1, 4, 2)}
    assert {tuple(g) for g in want} == toward


@pytest.mark.parametrize("reward", ["sparse", "potential"])
def test_hgg_propose_moves_toward_g_plus(base_states, reward):
    prog, state = with_curriculum(base_states[0], "hgg", reward=reward)
    T = prog.T
    ag, valid = _hand_pool(T)
    pool = state.pool.replace(ag=jnp.asarray(ag), valid=jnp.asarray(valid))
    obs0 = np.zeros((8, prog.O), np.float32)
    obs0[:, :2] = ag[:, 0]
    raw = np.repeat(obs0[:, None], T + 1, axis=1)
    state = prog.curriculum.observe(prog, state.replace(pool=pool), curricula.Episodes(
        goal=state.goals, success=jnp.zeros((8,), bool), obs=jnp.asarray(raw),
        ag=jnp.asarray(ag), slot=jnp.arange(8, dtype=jnp.int32),
        steps=jnp.full((8,), T, jnp.int32)))
    np.testing.assert_array_equal(np.asarray(state.curriculum_state.start_obs), obs0)
    new, m = jax.jit(prog.propose)(state)
    goals = np.asarray(new.goals)
    # V from the critic by hand (twin min at the deterministic action, clipped to the sparse
    # return range with the sparse reward only)
    obs = prog.policy_obs(jnp.asarray(raw), jnp.repeat(jnp.asarray(ag[:, :1]), T + 1, axis=1),
                          jnp.asarray(ag)).reshape(-1, prog.O + 4)
    a = sac.act(state.sac, obs, jax.random.PRNGKey(0), True)
    q = np.asarray(sac.q_values(state.sac.config, state.sac.critic_params, obs, a)).min(0)
    assert np.any(q > 0.0)  # the clip changes some values, so the two cases differ
    values = (np.clip(q, -100.0, 0.0) if reward == "sparse" else q).reshape(8, T + 1)
    # G+ and target starts as propose draws them
    _, k1, k2 = jax.random.split(state.rng, 3)
    gp = np.asarray(state.outcomes)[np.asarray(jax.random.choice(
        k1, state.outcomes.shape[0], (TINY.num_goals,), replace=False))]
    s0 = np.asarray(jax.vmap(prog.env.reset)(jax.random.split(k2, TINY.num_goals))
                    .info["achieved_goal"])
    want, want_total = _hgg_numpy(ag, values, valid, gp, s0, 3.0, 8.1 * 0.01 / 5.0)
    np.testing.assert_allclose(goals, want, atol=1e-5)
    np.testing.assert_allclose(float(m["curriculum/cost"]), want_total, rtol=1e-4)
    final = np.asarray(prog.env.final_goal)
    assert np.mean(np.linalg.norm(goals - final, axis=-1)) < 3.0
    assert np.mean(np.linalg.norm(np.asarray(state.goals) - final, axis=-1)) > 7.0


# ---- CURROT ----------------------------------------------------------------------------------
def test_success_estimate_and_ring_match_numpy():
    rng = np.random.default_rng(0)
    goal = rng.normal(size=(6, 2)).astype(np.float32)
    succ = (rng.uniform(size=6) > 0.5).astype(np.float32)
    valid = np.array([1, 1, 1, 1, 0, 1], bool)
    x = rng.normal(size=(3, 5, 2)).astype(np.float32)
    got = np.asarray(currot.success_estimate(x, goal, succ, valid, 0.7))
    want = np.zeros((3, 5))
    for i in range(3):
        for j in range(5):
            k = [np.exp(-np.sum((x[i, j] - goal[b]) ** 2) / (2 * 0.7**2)) * valid[b]
                 for b in range(6)]
            want[i, j] = np.dot(k, succ) / (np.sum(k) + currot.KERNEL_FLOOR)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    cs = currot.CurrotState(particles=jnp.zeros((4, 2)), goal=jnp.zeros((4, 2)),
                            success=jnp.zeros((4,)), valid=jnp.zeros((4,), bool),
                            ptr=jnp.asarray(3, jnp.int32))
    g = jnp.arange(12, dtype=jnp.float32).reshape(6, 2)  # 6 episodes into a ring of 4
    cs = currot.record_episodes(cs, g, jnp.array([1, 0, 1, 0, 1, 1], bool))
    ring_g, ring_s = np.zeros((4, 2)), np.zeros(4)
    for e in range(6):  # numpy ring: slot (3 + e) % 4, later episodes overwrite
        ring_g[(3 + e) % 4], ring_s[(3 + e) % 4] = np.asarray(g[e]), [1, 0, 1, 0, 1, 1][e]
    np.testing.assert_array_equal(np.asarray(cs.goal), ring_g)
    np.testing.assert_array_equal(np.asarray(cs.success), ring_s)
    assert bool(cs.valid.all()) and int(cs.ptr) == (3 + 6) % 4


def _w2(a, b):
    c = np.sum((a[:, None] - b[None]) ** 2, axis=-1)
    r, j = linear_sum_assignment(c)
    return np.sqrt(c[r, j].mean())


def _episodes_at(prog, goals, success):
    """Synthetic episodes: one at each goal [E, G], all with the same success (bool)."""
    E = goals.shape[0]
    return curricula.Episodes(goal=goals, success=jnp.full((E,), success),
                              obs=jnp.zeros((E, prog.T + 1, prog.O)),
                              ag=jnp.zeros((E, prog.T + 1, 2)),
                              slot=jnp.full((E,), 8, jnp.int32),
                              steps=jnp.full((E,), prog.T, jnp.int32))


@pytest.mark.parametrize("success", [1.0, 0.0])
def test_currot_moves_only_with_success(base_states, success):
    prog, state = with_curriculum(base_states[0], "currot")
    eps = currot.epsilon(prog)
    assert eps == pytest.approx(np.sqrt(1.5) / 18 * 12)  # √1.5 / 18 of the U maze's 12 units
    propose = jax.jit(prog.propose)
    observe = jax.jit(lambda s, e: prog.curriculum.observe(prog, s, e))
    g_plus = np.asarray(state.outcomes)
    dists = [_w2(np.asarray(state.curriculum_state.particles), g_plus)]
    first = np.asarray(state.curriculum_state.particles)
    for _ in range(4):
        # synthetic outcomes: an episode at each particle, all with the same success
        parts = state.curriculum_state.particles
        before = np.asarray(parts)
        state, m = propose(observe(state, _episodes_at(prog, parts, success > 0)))
        after = np.asarray(state.curriculum_state.particles)
        assert np.all(np.linalg.norm(after - before, axis=-1) <= eps + 1e-5)
        dists.append(_w2(after, g_plus))
        goals = np.asarray(state.goals)
        assert all(np.any(np.all(after == g, axis=-1)) for g in goals)  # goals are particles
    if success:
        assert all(b < a - 0.5 for a, b in zip(dists, dists[1:], strict=False)), dists
        assert float(m["curriculum/moved"]) > 0.9 * eps
    else:
        np.testing.assert_array_equal(np.asarray(state.curriculum_state.particles), first)
        assert dists[-1] == dists[0]


def test_currot_particle_moves_stop_where_success_stops():
    """Successes only up to x = 2 on a line toward targets at x = 10: particles at x = 0 go no
    farther than where the estimate stays ≥ δ; failing particles restart from the nearest
    success and from there go nowhere of lower estimate."""
    N = 6
    xs = np.linspace(0.0, 2.0, 21)
    goal = np.stack([np.concatenate([xs, xs + 3.0]), np.zeros(42)], -1).astype(np.float32)
    succ = np.concatenate([np.ones(21), np.zeros(21)]).astype(np.float32)  # fails beyond 3
    cs = currot.CurrotState(particles=jnp.asarray(np.array([[0.0, 0.0]] * 5 + [[4.0, 0.0]],
                                                           np.float32)),
                            goal=jnp.asarray(goal), success=jnp.asarray(succ),
                            valid=jnp.ones((42,), bool), ptr=jnp.zeros((), jnp.int32))
    targets = jnp.asarray(np.array([[10.0, 0.0]] * N, np.float32))
    lo, hi = np.array([-20.0, -20.0], np.float32), np.array([20.0, 20.0], np.float32)
    mu = lambda x: np.asarray(currot.success_estimate(  # noqa: E731
        jnp.asarray(x, jnp.float32), cs.goal, cs.success, cs.valid, 2.5))
    for seed in range(3):
        new, m = currot.move_particles(jax.random.PRNGKey(seed), cs, targets, 5.0, 0.6, lo, hi)
        new = np.asarray(new)
        assert np.all(mu(new[:5]) >= 0.6), new
        assert np.all(new[:5, 0] > 1.0) and np.all(new[:5, 0] < 3.5), new
        assert np.all(np.linalg.norm(new[:5], axis=-1) <= 5.0 + 1e-5)
        # the failing particle (x = 4) restarts at the successful end (x = 2, μ < δ there) and
        # moves only to a point of higher estimate (its own position is a candidate)
        assert float(m["curriculum/restarted"]) == pytest.approx(1 / N)
        assert new[5, 0] < 2.2 and mu(new[5:])[0] >= mu([[2.0, 0.0]])[0] - 1e-3, new


def test_currot_search_candidates_are_ball_and_segment():
    """The candidates: the particle itself, SEARCH_SAMPLES points uniform in the ball of radius
    min(ε, distance), mirrored into the half-ball toward the target where asked (an independent
    numpy reflection of the same draws), LINE_POINTS points on the segment."""
    rng = np.random.default_rng(1)
    N, G, eps = 64, 2, 0.8
    p = rng.normal(size=(N, G)).astype(np.float32)
    target = p + rng.normal(size=(N, G)).astype(np.float32) * 2.0
    target[0] = p[0] + np.array([0.3, 0.0], np.float32)  # nearer than ε: r is the distance
    key = jax.random.PRNGKey(3)
    full = np.asarray(currot.search_candidates(key, jnp.asarray(p), jnp.asarray(target), eps,
                                               jnp.zeros(N, bool)))
    half = np.asarray(currot.search_candidates(key, jnp.asarray(p), jnp.asarray(target), eps,
                                               jnp.ones(N, bool)))
    S, L = currot.SEARCH_SAMPLES, currot.LINE_POINTS
    assert full.shape == (N, 1 + S + L, G)
    d = target - p
    dist = np.linalg.norm(d, axis=-1)
    r = np.minimum(dist, eps)
    u = d / dist[:, None]
    np.testing.assert_array_equal(full[:, 0], p)
    np.testing.assert_allclose(full[:, 1 + S:], p[:, None] + r[:, None, None]
                               * (np.arange(1, L + 1) / L)[None, :, None] * u[:, None],
                               rtol=1e-5, atol=1e-5)
    off = (full[:, 1:1 + S] - p[:, None]) / r[:, None, None]
    assert np.all(np.linalg.norm(off, axis=-1) <= 1 + 1e-5)
    # uniform in the 2-D unit ball: P(|x| ≤ 1/2) = 1/4 (binomial 4 s.e. over N·S draws)
    inner = np.mean(np.linalg.norm(off, axis=-1) <= 0.5)
    assert abs(inner - 0.25) < 4 * np.sqrt(0.25 * 0.75 / (N * S))
    proj = np.sum(off * u[:, None], axis=-1)
    assert 0.4 < np.mean(proj < 0) < 0.6  # the full ball: about half behind the particle
    want = np.where((proj < 0)[..., None], off - 2 * proj[..., None] * u[:, None], off)
    np.testing.assert_allclose((half[:, 1:1 + S] - p[:, None]) / r[:, None, None], want,
                               rtol=1e-4, atol=1e-5)


def test_currot_picks_nearest_feasible_candidate():
    """move_particles' choice equals a naive loop over the same candidates: the one nearest the
    target among μ ≥ δ (else the one of highest μ)."""
    rng = np.random.default_rng(2)
    B, N = 40, 8
    goal = rng.uniform(-2, 2, size=(B, 2)).astype(np.float32)
    succ = (goal[:, 0] < 0.5).astype(np.float32)  # success on the west side only
    cs = currot.CurrotState(particles=jnp.asarray(rng.uniform(-1.5, 0.0, size=(N, 2)),
                                                  jnp.float32),
                            goal=jnp.asarray(goal), success=jnp.asarray(succ),
                            valid=jnp.ones((B,), bool), ptr=jnp.zeros((), jnp.int32))
    target = np.array([3.0, 0.0], np.float32)
    targets = jnp.asarray(np.tile(target, (N, 1)))  # one target: the assignment is moot
    lo, hi = np.full(2, -5.0, np.float32), np.full(2, 5.0, np.float32)
    eps, delta = 1.0, 0.5
    key = jax.random.PRNGKey(7)
    new, m = currot.move_particles(key, cs, targets, eps, delta, lo, hi)
    mu = lambda x: np.asarray(currot.success_estimate(  # noqa: E731
        jnp.asarray(x, jnp.float32), cs.goal, cs.success, cs.valid, 0.5 * eps))
    p = np.asarray(cs.particles)
    feasible = mu(p) >= delta
    assert float(m["curriculum/restarted"]) == pytest.approx(np.mean(~feasible))
    assert feasible.sum() >= N // 2
    _, k_search = jax.random.split(key)
    cand = np.clip(np.asarray(currot.search_candidates(k_search, cs.particles, targets, eps,
                                                       jnp.ones(N, bool))), lo, hi)
    for i in np.flatnonzero(feasible):
        best, best_d = None, np.inf
        for c in cand[i]:
            if mu(c[None])[0] >= delta and np.linalg.norm(c - target) < best_d:
                best, best_d = c, np.linalg.norm(c - target)
        np.testing.assert_allclose(np.asarray(new)[i], best, rtol=1e-6, atol=1e-6)
        assert best_d < np.linalg.norm(p[i] - target)  # each particle gained ground


def test_currot_half_ball_goes_around_an_oblique_wall():
    """Success everywhere near the start except on the straight line east (a wall on the axis
    from x = 0.3 on): the segment toward the target at x = 6 is blocked, the half-ball search
    moves the particles off the axis, nearer the target than the segment gets."""
    gx, gy = np.meshgrid(np.linspace(-1, 3, 41), np.linspace(-1.5, 1.5, 31))
    goal = np.stack([gx.ravel(), gy.ravel()], -1).astype(np.float32)
    succ = ~((goal[:, 0] > 0.3) & (np.abs(goal[:, 1]) < 0.4))
    cs = currot.CurrotState(particles=jnp.zeros((4, 2)), goal=jnp.asarray(goal),
                            success=jnp.asarray(succ, jnp.float32),
                            valid=jnp.ones(goal.shape[:1], bool), ptr=jnp.zeros((), jnp.int32))
    targets = jnp.asarray(np.tile(np.array([6.0, 0.0], np.float32), (4, 1)))
    lo, hi = np.full(2, -5.0, np.float32), np.full(2, 5.0, np.float32)
    new, _ = currot.move_particles(jax.random.PRNGKey(0), cs, targets, 1.5, 0.8, lo, hi)
    new = np.asarray(new)
    mu = lambda x: np.asarray(currot.success_estimate(  # noqa: E731
        jnp.asarray(x, jnp.float32), cs.goal, cs.success, cs.valid, 0.75))
    line = np.stack([np.linspace(0, 1.5, 11), np.zeros(11)], -1).astype(np.float32)
    segment_best = line[np.flatnonzero(mu(line) >= 0.8).max(), 0]  # where the segment stops
    assert segment_best <= 0.45
    assert np.all(mu(new) >= 0.8) and np.all(np.abs(new[:, 1]) > 0.3), new
    gained = 6.0 - np.linalg.norm(new - [6.0, 0.0], axis=-1)
    assert np.all(gained > segment_best + 0.3), new


def test_currot_uniform_target_spreads_the_particles(base_states):
    """currot_target="uniform": with every episode a success the particles spread toward the
    free goal space (W2 to a uniform free sample shrinks), not toward G+."""
    prog, state = with_curriculum(base_states[0], "currot", currot_target="uniform")
    lo, hi = uniform.goal_box(prog)
    ref = np.asarray(uniform.sample_free(jax.random.PRNGKey(5), 100, lo, hi,
                                         uniform.free_test(prog.env)))
    propose = jax.jit(prog.propose)
    observe = jax.jit(lambda s, e: prog.curriculum.observe(prog, s, e))
    parts = np.asarray(state.curriculum_state.particles)
    spread0 = np.mean(np.std(parts, axis=0))
    to_free = [_w2(parts, ref)]
    for _ in range(4):
        state, _ = propose(observe(state, _episodes_at(prog, state.curriculum_state.particles,
                                                        True)))
        parts = np.asarray(state.curriculum_state.particles)
        to_free.append(_w2(parts, ref))
    assert all(b < a - 0.3 for a, b in zip(to_free, to_free[1:], strict=False)), to_free
    # the particles fan out over the maze (G+ is a blob of the start's spread: toward it they
    # would keep their spread)
    assert np.mean(np.std(parts, axis=0)) > 2.5 * spread0, (spread0, np.std(parts, axis=0))
