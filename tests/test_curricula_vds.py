"""VDS (`outpace_jax.curricula.vds`): the defaults against CURROT's maze setting, the members'
initialisation against torch.nn.Linear's bounds, the disagreement and the ensemble's TD update
against float64 numpy references (a hand-written forward and backward pass, Adam by its formula,
the TD target from the live members where τ = 1), draws proportional to the disagreement, valid
goals, vmap over seeds, the trainer's `learns_values` hook, and the behaviour the method relies
on: the ensemble agrees where it has data."""

import dataclasses
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from outpace_jax import curricula, replay, sac
from outpace_jax.curricula import uniform, vds
from outpace_jax.trainer import Program, schedule
from tests.test_curricula import _free_numpy
from tests.test_trainer import TINY

VDS_TINY = dataclasses.replace(TINY, curriculum="vds", vds_candidates=64)


# ---- float64 numpy references ----------------------------------------------------------------
def _layers(params, member=None):
    """[(W, b)] of one MLP (a member of a stacked ensemble when `member` is given), float64."""
    tree = params["params"]
    out = []
    for i in range(len(tree)):
        w, b = tree[f"Dense_{i}"]["kernel"], tree[f"Dense_{i}"]["bias"]
        if member is not None:
            w, b = w[member], b[member]
        out.append((np.asarray(w, np.float64), np.asarray(b, np.float64)))
    return out


def _forward(layers, x, act="relu"):
    """Activations [x, h1, …, out] of an MLP with ReLU or tanh hidden layers."""
    f = {"relu": lambda z: np.maximum(z, 0.0), "tanh": np.tanh}[act]
    hs = [np.asarray(x, np.float64)]
    for i, (w, b) in enumerate(layers):
        z = hs[-1] @ w + b
        hs.append(f(z) if i < len(layers) - 1 else z)
    return hs


def _mse_grads(layers, x, y, act="relu"):
    """(loss, [(dW, db)]) of mean_b (net(x_b) − y_b)², by backpropagation."""
    hs = _forward(layers, x, act)
    q = hs[-1][:, 0]
    delta = (2.0 * (q - y) / len(y))[:, None]
    grads = [None] * len(layers)
    for i in reversed(range(len(layers))):
        grads[i] = (hs[i].T @ delta, delta.sum(0))
        delta = delta @ layers[i][0].T
        if i > 0:  # the activation's derivative, from its output h
            delta = delta * ((hs[i] > 0) if act == "relu" else (1.0 - hs[i] ** 2))
    return np.mean((q - y) ** 2), grads


def _actor_np(actor_params, obs, action_size):
    """The SAC actor's deterministic action tanh(μ), μ the first half of its output."""
    return np.tanh(_forward(_layers(actor_params), obs)[-1][:, :action_size])


def _disagreement_np(params, obs, action, gamma, clip, config=VDS_TINY):
    """std over members (a loop, float64) of Q_e(obs, action), each clipped to
    [−1/(1 − γ), 0] first when clip."""
    x = np.concatenate([np.asarray(obs, np.float64), np.asarray(action, np.float64)], axis=-1)
    q = [_forward(_layers(params, e), x, config.vds_activation)[-1][:, 0]
         for e in range(config.vds_ensemble)]
    q = np.stack(q)
    return np.std(np.clip(q, -1.0 / (1.0 - gamma), 0.0) if clip else q, axis=0)


def _perturb(params, key, scale=0.5):
    """params + scale·N(0, 1): members far apart, values of both signs (so the clip acts)."""
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(key, len(leaves))
    return jax.tree.unflatten(tree, [x + scale * jax.random.normal(k, x.shape)
                                     for x, k in zip(leaves, keys, strict=True)])


# ---- config ------------------------------------------------------------------------------------
def test_defaults_are_currots_maze_setting():
    """CURROT's maze experiment: VDS_NQ 5, VDS_LR 5e-4; its teacher: n_samples 1,000, a
    128-128-128 tanh ensemble, no target network (τ = 1 after every update), no clip, SAC's
    sampled action, one start per candidate and one distribution for every episode's draw."""
    from outpace_jax.config import TrainConfig

    c = TrainConfig(curriculum="vds")
    assert (c.vds_ensemble, c.vds_candidates, c.vds_lr, c.vds_tau, c.vds_target_every) == \
        (5, 1000, 5e-4, 1.0, 1)
    assert (c.vds_hidden, c.vds_activation) == ((128, 128, 128), "tanh")
    assert (c.vds_clip, c.vds_sampled_action, c.vds_start_per_candidate) == (False, True, True)
    assert c.vds_free_candidates  # not CURROT's (the whole box): proposed goals stay free


@pytest.mark.parametrize("field,value", [("vds_ensemble", 1), ("vds_candidates", 0),
                                         ("vds_lr", 0.0), ("vds_tau", 1.5), ("vds_tau", 0.0),
                                         ("vds_target_every", 0), ("vds_hidden", ()),
                                         ("vds_hidden", (8, 0))])
def test_bad_vds_config_names_the_value(field, value):
    with pytest.raises(ValueError, match=re.escape(f"{field}={value}")):
        dataclasses.replace(VDS_TINY, **{field: value})


def test_vds_is_a_sparse_reward_baseline_that_learns_values():
    from outpace_jax.config import resolve

    cur = curricula.get("vds")
    assert cur.learns_values and not cur.episode_noise and not cur.learns_potential
    assert not any(c.learns_values for n, c in curricula.CURRICULA.items() if n != "vds")
    assert resolve(VDS_TINY).reward == "sparse"
    plans = [schedule(VDS_TINY, r) for r in range(4)]
    assert all(p.f_steps == 0 and p.cnml_epochs == 0 for p in plans)
    assert any(p.propose for p in plans) and any(p.sac_updates for p in plans)


# ---- members --------------------------------------------------------------------------------
def test_member_init_is_torch_linear_default():
    """Every kernel and bias of a member starts uniform on ±1/√fan_in (fan_in the layer's input
    width): within the bound, reaching close to it, with the uniform law's std bound/√3; the
    members of an ensemble start apart."""
    net = vds.Member((64, 48), "tanh")
    cs = vds.ensemble_init(jax.random.PRNGKey(0), net, 30, 10, 3, 1e-3)
    for e in range(3):
        for (w, b), fan_in in zip(_layers(cs.params, e), (40, 64, 48), strict=True):
            bound = 1.0 / math.sqrt(fan_in)
            for x in (w, b):
                assert np.all(np.abs(x) <= bound)
            assert np.abs(w).max() > 0.9 * bound
            np.testing.assert_allclose(w.std(), bound / math.sqrt(3), rtol=0.15)
    w0, w1 = _layers(cs.params, 0)[0][0], _layers(cs.params, 1)[0][0]
    assert not np.allclose(w0, w1)
    np.testing.assert_array_equal(np.asarray(cs.target_params["params"]["Dense_0"]["kernel"]),
                                  np.asarray(cs.params["params"]["Dense_0"]["kernel"]))


# ---- disagreement ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def vds_program():
    return Program(VDS_TINY)


@pytest.fixture(scope="module")
def vds_states(vds_program):
    """Two fresh VDS_TINY states (seeds 0, 1), host copies."""
    init = jax.jit(vds_program.init)
    return [jax.device_get(init(jax.random.PRNGKey(s), vds_program.default_hparams()))
            for s in (0, 1)]


@pytest.mark.parametrize("clip", [False, True])
def test_disagreement_equals_numpy_std(vds_program, vds_states, clip):
    state = vds_states[0]
    params = _perturb(state.curriculum_state.params, jax.random.PRNGKey(1))
    obs = jax.random.uniform(jax.random.PRNGKey(2), (50, vds_program.env.observation_size),
                             minval=-1.5, maxval=1.5)
    action = _actor_np(state.sac.actor_params, obs, state.sac.action_size)
    d = jax.jit(vds.disagreement, static_argnums=(0, 5))
    got = np.asarray(d(vds.member_net(vds_program), params, obs, jnp.asarray(action, jnp.float32),
                       0.99, clip))
    want = _disagreement_np(params, obs, action, 0.99, clip)
    other = _disagreement_np(params, obs, action, 0.99, not clip)
    assert got.shape == (50,) and np.std(want) > 0.05  # not all clipped to one value
    assert np.max(np.abs(want - other)) > 0.05  # the clip acts on these values
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("per_candidate", [True, False])
def test_propose_draws_candidates_by_their_disagreement(vds_program, vds_states, per_candidate):
    """propose's goals are candidates of the free space (recomputed from its keys), and its
    mean disagreement equals the numpy one: at a start of each candidate's own, one row shared
    by the K goals (CURROT's), or at a start of each goal's own, a row per goal. The policy's
    actions are SAC's sampled ones for the same key."""
    config = dataclasses.replace(VDS_TINY, vds_start_per_candidate=per_candidate)
    prog = vds_program if per_candidate else Program(config)
    state = jax.device_put(vds_states[1])
    state = state.replace(curriculum_state=state.curriculum_state.replace(
        params=_perturb(state.curriculum_state.params, jax.random.PRNGKey(3))))
    new, m = jax.jit(prog.propose)(state)
    K, N = config.num_goals, config.vds_candidates
    _, k_reset, k_cand, k_act, _ = jax.random.split(state.rng, 5)
    lo, hi = uniform.goal_box(prog)
    cand = np.asarray(uniform.sample_free(k_cand, N, lo, hi, uniform.free_test(prog.env)))
    start = jax.vmap(prog.env.reset)(jax.random.split(k_reset, N if per_candidate else K))
    s0, ag0 = np.asarray(start.obs[:, :prog.O]), np.asarray(start.info["achieved_goal"])
    if per_candidate:  # candidate n at start n
        obs = prog.policy_obs(jnp.asarray(s0), jnp.asarray(ag0), jnp.asarray(cand))
    else:  # row k: every candidate at start k
        obs = prog.policy_obs(jnp.asarray(np.repeat(s0, N, 0)), jnp.asarray(np.repeat(ag0, N, 0)),
                              jnp.asarray(np.tile(cand, (K, 1))))
    action = sac.act(state.sac, obs, k_act, False)
    d = _disagreement_np(state.curriculum_state.params, obs, action, 0.99, False, config)
    d = np.broadcast_to(d.reshape(-1, N), (K, N))
    np.testing.assert_allclose(float(m["curriculum/disagreement"]), d.mean(), rtol=1e-4)
    goals = np.asarray(new.goals)
    dist = np.linalg.norm(goals[:, None] - cand[None], axis=-1)  # [K, N]
    assert np.all(dist.min(axis=1) < 1e-5)
    idx = list(np.argmin(dist, axis=1))
    assert all(d[k, i] > 0 for k, i in enumerate(idx))
    np.testing.assert_allclose(float(m["curriculum/disagreement_goals"]),
                               np.mean([d[k, i] for k, i in enumerate(idx)]), rtol=1e-4)
    assert float(m["curriculum/uniform_draws"]) == 0.0
    assert not np.array_equal(np.asarray(new.rng), np.asarray(state.rng))


def test_draws_are_proportional_to_the_weights():
    """Empirical frequencies of n draws per column within 4 binomial standard errors of
    w / Σw; a row without weight draws uniformly."""
    n = 20_000
    w = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 0.5], np.float32)
    weights = jnp.concatenate([jnp.tile(jnp.asarray(w)[None], (n, 1)),
                               jnp.zeros((n, w.size))], axis=0)
    idx, flat = jax.jit(vds.pick_candidates)(jax.random.PRNGKey(0), weights)
    idx, flat = np.asarray(idx), np.asarray(flat)
    assert idx.dtype == np.int32 and not flat[:n].any() and flat[n:].all()
    for rows, p in ((idx[:n], w / w.sum()), (idx[n:], np.full(w.size, 1.0 / w.size))):
        freq = np.bincount(rows, minlength=w.size) / n
        tol = 4.0 * np.sqrt(p * (1.0 - p) / n)
        assert np.all(np.abs(freq - p) <= tol + 1e-12), (freq, p)
    assert np.sum(idx[:n] == 0) == 0  # no disagreement: never drawn


# ---- the ensemble's TD update --------------------------------------------------------------------
@pytest.mark.parametrize("act,clip,tau,every", [("relu", True, 0.3, 2), ("tanh", False, 1.0, 1)])
def test_td_update_equals_numpy_backprop_and_adam(act, clip, tau, every):
    """Three updates of a 3-member ensemble (two hidden layers), each member on its own batch:
    losses, parameters, Adam and the targets equal a float64 numpy loop over members.
    The authors' rule (ReLU, clip, a soft target every 2 updates): γ = 0.5, targets clipped to
    [−2, 0], with target offsets that push them past both ends of the clip. CURROT's (tanh, no
    clip, τ = 1 after every update): the loop takes its TD targets from the members themselves
    as they are before the step, with no target network at all."""
    net = vds.Member((6, 5), act)
    M, B, D, A = 3, 7, 4, 2  # members, rows, input and action widths
    gamma, lr = 0.5, 1e-2
    live = tau == 1.0 and every == 1
    cs = vds.ensemble_init(jax.random.PRNGKey(0), net, D, A, M, lr)
    if not live:
        shift = jnp.array([[1.0], [0.0], [-4.0]])  # final bias offsets of the targets
        last = f"Dense_{len(net.hidden)}"
        tgt = cs.target_params
        tgt = {"params": {**tgt["params"], last: {**tgt["params"][last],
                                                  "bias": tgt["params"][last]["bias"] + shift}}}
        cs = cs.replace(target_params=tgt)
    rng = np.random.default_rng(0)
    batches = [sac.Transition(
        obs=jnp.asarray(rng.normal(size=(M, B, D)), jnp.float32),
        action=jnp.asarray(rng.uniform(-1, 1, (M, B, A)), jnp.float32),
        reward=jnp.asarray(-(rng.uniform(size=(M, B)) > 0.3).astype(np.float32)),
        next_obs=jnp.asarray(rng.normal(size=(M, B, D)), jnp.float32),
        done=jnp.asarray(rng.uniform(size=(M, B)) > 0.7, jnp.float32)) for _ in range(3)]
    next_actions = [jnp.asarray(rng.uniform(-1, 1, (M, B, A)), jnp.float32) for _ in range(3)]
    step = jax.jit(lambda c, b, a: vds.td_update(net, c, b, a, gamma, lr, tau, every, clip))

    ref = [{"p": _layers(cs.params, e), "t": _layers(cs.target_params, e)} for e in range(M)]
    for r in ref:
        r["m"] = [(np.zeros_like(w), np.zeros_like(b)) for w, b in r["p"]]
        r["v"] = [(np.zeros_like(w), np.zeros_like(b)) for w, b in r["p"]]
    clipped = 0
    for t, (b, a) in enumerate(zip(batches, next_actions, strict=True), start=1):
        cs, metrics = step(cs, b, a)
        losses = []
        for e, r in enumerate(ref):
            x2 = np.concatenate([np.asarray(b.next_obs[e]), np.asarray(a[e])], -1)
            q2 = _forward(r["p"] if live else r["t"], x2, act)[-1][:, 0]
            raw = np.asarray(b.reward[e]) + gamma * (1 - np.asarray(b.done[e])) * q2
            y = np.clip(raw, -1.0 / (1.0 - gamma), 0.0) if clip else raw
            clipped += int(np.sum(raw != np.clip(raw, -1.0 / (1.0 - gamma), 0.0)))
            x = np.concatenate([np.asarray(b.obs[e]), np.asarray(b.action[e])], -1)
            loss, grads = _mse_grads(r["p"], x, y, act)
            losses.append(loss)
            for i, (gw, gb) in enumerate(grads):
                new = []
                for j, g in enumerate((gw, gb)):
                    m = 0.9 * r["m"][i][j] + 0.1 * g
                    v = 0.999 * r["v"][i][j] + 0.001 * g**2
                    r["m"][i] = (m, r["m"][i][1]) if j == 0 else (r["m"][i][0], m)
                    r["v"][i] = (v, r["v"][i][1]) if j == 0 else (r["v"][i][0], v)
                    mh, vh = m / (1 - 0.9**t), v / (1 - 0.999**t)
                    new.append(r["p"][i][j] - lr * mh / (np.sqrt(vh) + vds.ADAM_EPS))
                r["p"][i] = tuple(new)
            if live:  # nothing to track: the next targets come from r["p"] itself
                r["t"] = list(r["p"])
            elif t % every == 0:
                r["t"] = [((1 - tau) * tw + tau * pw, (1 - tau) * tb + tau * pb)
                          for (tw, tb), (pw, pb) in zip(r["t"], r["p"], strict=True)]
        np.testing.assert_allclose(float(metrics["curriculum/ensemble_loss"]), np.mean(losses),
                                   rtol=1e-4)
        for e, r in enumerate(ref):
            for got, want in ((_layers(cs.params, e), r["p"]),
                              (_layers(cs.target_params, e), r["t"])):
                for (gw, gb), (ww, wb) in zip(got, want, strict=True):
                    np.testing.assert_allclose(gw, ww, rtol=1e-4, atol=1e-5)
                    np.testing.assert_allclose(gb, wb, rtol=1e-4, atol=1e-5)
    # both cases reach past the clip's range, so with clip it acts and without it would have
    assert int(cs.step) == 3 and clipped > 5


# ---- jit/vmap, the trainer hook --------------------------------------------------------------
def _batches(prog, state, n, seed):
    """n SAC-shaped batches [n, B, …] of random policy inputs (sparse rewards, some done)."""
    k = jax.random.split(jax.random.PRNGKey(seed), 4)
    B, D = VDS_TINY.batch_size, prog.env.observation_size
    done = jax.random.uniform(k[2], (n, B)) > 0.8
    return sac.Transition(obs=jax.random.normal(k[0], (n, B, D)),
                          action=jax.random.uniform(k[1], (n, B, prog.A), minval=-1, maxval=1),
                          reward=done.astype(jnp.float32) - 1.0,
                          next_obs=jax.random.normal(k[3], (n, B, D)),
                          done=done.astype(jnp.float32))


def test_vmap_over_seeds_equals_each_seed(vds_program, vds_states):
    prog = vds_program
    cur = prog.curriculum

    def both(state, batches, key):
        state, m_learn = cur.learn(prog, state, batches, key)
        state, m_prop = cur.propose(prog, state)
        return state, {**m_learn, **m_prop}

    args = [(s, _batches(prog, s, 2, i), jax.random.PRNGKey(20 + i))
            for i, s in enumerate(vds_states)]
    alone = [jax.device_get(jax.jit(both)(*a)) for a in args]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *args)
    batched = jax.device_get(jax.jit(jax.vmap(both))(*stacked))
    for i, (s_i, m_i) in enumerate(alone):
        got = jax.tree.map(lambda x, i=i: x[i], (batched[0].goals, batched[0].curriculum_state,
                                                 batched[1]))
        for a, b in zip(jax.tree.leaves((s_i.goals, s_i.curriculum_state, m_i)),
                        jax.tree.leaves(got), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
        assert int(s_i.curriculum_state.step) == 2
    assert not np.array_equal(alone[0][0].goals, alone[1][0].goals)


def test_goals_are_free_cells_of_the_u_maze(vds_program, vds_states):
    """Initial and proposed goals on PointUMaze lie in the goal box and in its free cells
    (the independent wall-cell loop of test_curricula), with every candidate a free draw."""
    prog = vds_program
    layout, lo, hi = prog.env.layout, *uniform.goal_box(prog)
    propose = jax.jit(prog.propose)
    goals = [np.asarray(s.goals) for s in vds_states]
    state = jax.device_put(vds_states[0])
    for _ in range(5):
        state, _ = propose(state)
        goals.append(np.asarray(state.goals))
    goals = np.concatenate(goals)
    assert goals.shape == (7 * VDS_TINY.num_goals, 2)
    assert np.all((goals >= lo) & (goals <= hi))
    assert _free_numpy(layout, goals, uniform.FREE_MARGIN).all()
    assert len(np.unique(goals, axis=0)) > VDS_TINY.num_goals


def test_box_candidates_include_the_walls(vds_states):
    """`vds_free_candidates=False` (CURROT's teacher): the candidates are uniform on the whole
    goal box, so a share of them lies in wall cells (the independent wall-cell loop; the free
    sampler's share is 0, above), and every proposed goal is one of them, in the box."""
    prog = Program(dataclasses.replace(VDS_TINY, vds_free_candidates=False))
    propose = jax.jit(prog.propose)
    state = jax.device_put(vds_states[0])
    new, _ = propose(state)
    _, _, k_cand, _, _ = jax.random.split(state.rng, 5)
    lo, hi = uniform.goal_box(prog)
    cand = np.asarray(uniform.sample_free(k_cand, VDS_TINY.vds_candidates, lo, hi, None))
    in_wall = ~_free_numpy(prog.env.layout, cand, uniform.FREE_MARGIN)
    box = np.asarray(jax.random.uniform(jax.random.PRNGKey(9), (4000, 2), minval=lo, maxval=hi))
    wall_share = 1.0 - _free_numpy(prog.env.layout, box, uniform.FREE_MARGIN).mean()
    assert wall_share > 0.2  # the U maze's walls and margins: a share the draws must show
    sd = np.sqrt(wall_share * (1 - wall_share) / len(cand))
    assert abs(in_wall.mean() - wall_share) < 4 * sd, (in_wall.mean(), wall_share)
    goals = np.asarray(new.goals)
    assert np.all((goals >= lo) & (goals <= hi))
    assert np.min(np.linalg.norm(goals[:, None] - cand[None], axis=-1), axis=1).max() < 1e-6
    for _ in range(3):  # and the proposals themselves put goals in the walls
        new, _ = propose(new)
        goals = np.concatenate([goals, np.asarray(new.goals)])
    assert (~_free_numpy(prog.env.layout, goals, uniform.FREE_MARGIN)).mean() > 0.1


@pytest.fixture(scope="module")
def filled_state(vds_program, vds_states):
    """vds_states[0] with 8 random-walk episodes of 100 steps in its main buffer, host copy."""
    prog, T = vds_program, vds_program.T
    k = jax.random.split(jax.random.PRNGKey(4), 2)
    raw = jnp.cumsum(0.2 * jax.random.normal(k[0], (8, T + 1, prog.O)), axis=1)
    act = jax.random.uniform(k[1], (8, T, prog.A), minval=-1, maxval=1)
    goal = jnp.broadcast_to(prog.env.final_goal, (8, T, 2))
    state = jax.device_put(vds_states[0])
    main = jax.jit(replay.add_episodes)(state.main, raw, raw[..., :2], goal, act,
                                        jnp.zeros((8,), jnp.int32), jnp.full((8,), T, jnp.int32))
    assert int(main.size) == 8 * T
    return jax.device_get(state.replace(main=main))


def test_sac_updates_train_the_ensemble_and_leave_sac_as_without_it(vds_program, filled_state):
    """Through `Program.sac_updates`, the ensemble takes one step per SAC update, and nothing
    else changes: SAC's parameters equal those of the uniform curriculum (another sparse-reward
    baseline, without the hook) from the same state, bit for bit; its metrics are reported."""
    n = 8
    prog_u = Program(dataclasses.replace(VDS_TINY, curriculum="uniform"))
    s_v, m_v = jax.jit(lambda s: vds_program.sac_updates(s, n))(jax.device_put(filled_state))
    s_u, m_u = jax.jit(lambda s: prog_u.sac_updates(s, n))(
        jax.device_put(filled_state).replace(curriculum_state=()))
    assert int(s_v.curriculum_state.step) == n
    for a, b in zip(jax.tree.leaves(s_v.sac), jax.tree.leaves(s_u.sac), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(s_v.rng), np.asarray(s_u.rng))
    assert set(m_v) - set(m_u) == {"curriculum/ensemble_loss", "curriculum/ensemble_q"}
    assert all(np.isfinite(float(v)) for v in m_v.values())
    moved = [not np.array_equal(a, b) for a, b in zip(
        jax.tree.leaves(filled_state.curriculum_state.params),
        jax.tree.leaves(s_v.curriculum_state.params), strict=True)]
    assert all(moved)


# ---- behaviour ---------------------------------------------------------------------------------
def test_ensemble_agrees_on_goals_it_has_data_for(vds_program, vds_states):
    """The mechanism VDS relies on: an ensemble that starts out disagreeing everywhere (member
    offsets −1 … −3 on the output) and learns, through `VDS.learn`, from transitions near the
    start that reach goals near the start (done, reward 0) comes to agree on those goals, but
    not on the far arm of the U maze, where it has no data."""
    prog = vds_program
    state = jax.device_put(vds_states[0])
    cs = state.curriculum_state
    last = f"Dense_{len(VDS_TINY.vds_hidden)}"
    shift = jnp.linspace(-1.0, -3.0, VDS_TINY.vds_ensemble)[:, None]
    params = {"params": {**cs.params["params"], last: {
        **cs.params["params"][last], "bias": cs.params["params"][last]["bias"] + shift}}}
    state = state.replace(curriculum_state=cs.replace(
        params=params, target_params=jax.tree.map(jnp.copy, params)))
    start = jax.vmap(prog.env.reset)(jax.random.split(jax.random.PRNGKey(5), 1))
    s0, ag0 = start.obs[0, :prog.O], start.info["achieved_goal"][0]

    n, B = 300, VDS_TINY.batch_size
    k = jax.random.split(jax.random.PRNGKey(7), 4)
    raw = s0[None, None] + 0.1 * jax.random.normal(k[0], (n, B, prog.O))
    nxt = raw + 0.05 * jax.random.normal(k[1], (n, B, prog.O))
    # the point's position is its achieved goal; each goal is reached at the next state
    goal = nxt[..., :2] + jax.random.uniform(k[2], (n, B, 2), minval=-0.3, maxval=0.3)
    batches = sac.Transition(
        obs=prog.policy_obs(raw, raw[..., :2], goal),
        action=jax.random.uniform(k[3], (n, B, prog.A), minval=-1, maxval=1),
        reward=jnp.zeros((n, B)), next_obs=prog.policy_obs(nxt, nxt[..., :2], goal),
        done=jnp.ones((n, B)))

    near = np.asarray(ag0) + np.random.default_rng(0).uniform(-0.25, 0.25, (200, 2))
    lo, hi = uniform.goal_box(prog)
    free = np.asarray(uniform.sample_free(jax.random.PRNGKey(6), 2000, lo, hi,
                                          uniform.free_test(prog.env)))
    far = free[np.linalg.norm(free - np.asarray(prog.env.final_goal), axis=-1) < 2.0][:200]
    assert len(far) > 50

    def d(state, goals):
        obs = prog.policy_obs(jnp.broadcast_to(s0, (len(goals), prog.O)),
                              jnp.broadcast_to(ag0, goals.shape), jnp.asarray(goals))
        action = sac.act(state.sac, obs, jax.random.PRNGKey(9), False)
        return float(jnp.mean(vds.disagreement(vds.member_net(prog), state.curriculum_state.params,
                                               obs, action, state.hp.gamma, VDS_TINY.vds_clip)))

    before = d(state, near), d(state, far)
    state, m = jax.jit(lambda s, b: prog.curriculum.learn(prog, s, b, jax.random.PRNGKey(8)))(
        state, batches)
    after = d(state, near), d(state, far)
    assert int(state.curriculum_state.step) == n
    assert min(before) > 0.5, before  # the offsets alone have std 0.71
    assert after[0] < 0.2 * before[0], (before, after)
    assert after[1] > 3.0 * after[0], (before, after)
