"""f_φ: Eq. 5 against a hand computation; on a chain with known steps-to-goal, the trained
potential orders states by temporal distance and keeps |f(s′) − f(s)| near the bound b."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import spearmanr

from outpace_jax import potential

N = 11  # chain states 0..N-1, x_i evenly spaced in [−1, 1]
XS = np.linspace(-1.0, 1.0, N).astype(np.float32)


def _np_member(params, m, x, act):
    layers = params["params"]
    n = len(layers)
    for i in range(n):
        w = np.asarray(layers[f"Dense_{i}"]["kernel"][m], np.float64)
        b = np.asarray(layers[f"Dense_{i}"]["bias"][m], np.float64)
        x = x @ w + b
        if i < n - 1:
            x = act(x)
    return x[..., 0]


def test_loss_matches_hand_computation():
    cfg = potential.PotentialConfig(ensemble=3, hidden=(8, 8), activation="tanh")
    hp = potential.PotentialHParams(lam=5.0, bound=0.01, target_noise=0.3)
    st = potential.init(jax.random.PRNGKey(0), cfg, 2, hp)
    k = jax.random.split(jax.random.PRNGKey(1), 4)
    batch = potential.Batch(*(jax.random.normal(k[i], (32, 2)) for i in range(3)))
    noise = jax.random.normal(k[3], (32, 2))
    total, m = potential.loss(st, st.params, batch, batch.goal + 0.3 * noise)

    ag, nxt, g = (np.asarray(x, np.float64) for x in (batch.ag, batch.next_ag, batch.goal))
    sg = g + 0.3 * np.asarray(noise, np.float64)
    ref = 0.0
    for j in range(3):
        f = lambda a, j=j: _np_member(st.params, j, np.concatenate([a, g], -1), np.tanh)
        pen = np.mean(np.maximum(np.abs(f(nxt) - f(ag)) - 0.01, 0.0) ** 2)
        ref += f(nxt).mean() - f(sg).mean() + 5.0 * pen
    assert float(total) == pytest.approx(ref, rel=1e-4, abs=1e-5)
    assert float(m["penalty"]) > 0  # the penalty term is exercised


def _chain_batch():
    """Every (state i, goal k ≠ i) with one step toward k: s = x_i, s′ = x_{i ± 1}."""
    i, k = np.meshgrid(np.arange(N), np.arange(N), indexing="ij")
    i, k = i[i != k], k[i != k]
    j = i + np.sign(k - i)
    col = lambda v: jnp.asarray(XS[v][:, None])
    return potential.Batch(ag=col(i), next_ag=col(j), goal=col(k)), (i, j, k)


@pytest.fixture(scope="module", params=[("relu", 1.0), ("tanh", 0.1)], ids=["paper", "official"])
def trained(request):
    act, bound = request.param
    cfg = potential.PotentialConfig(activation=act)
    hp = potential.PotentialHParams(lr=1e-3, bound=bound, target_noise=0.05)
    st = potential.init(jax.random.PRNGKey(2), cfg, 1, hp)
    batch, idx = _chain_batch()
    train = jax.jit(potential.train_block, static_argnames="n_steps")
    st, m = train(st, batch, jax.random.PRNGKey(3), n_steps=4000)
    assert np.isfinite(float(m["loss"]))
    return st, batch, idx, bound


def test_potential_orders_states_by_steps_to_goal(trained):
    st, _, _, _ = trained
    x = jnp.asarray(XS[:, None])
    corrs = []
    for k in range(N):
        f = np.asarray(potential.value(st, x, jnp.broadcast_to(x[k], x.shape)))
        corrs.append(spearmanr(f, -np.abs(np.arange(N) - k)).statistic)
    assert np.mean(corrs) > 0.95 and np.min(corrs) > 0.85, corrs
    # and an untrained ensemble does not pass the same bar
    fresh = potential.init(jax.random.PRNGKey(2), st.config, 1, st.hparams)
    f0 = [spearmanr(np.asarray(potential.value(fresh, x, jnp.broadcast_to(x[k], x.shape))),
                    -np.abs(np.arange(N) - k)).statistic for k in range(N)]
    assert np.mean(f0) < 0.9


def test_lipschitz_penalty_keeps_steps_near_bound(trained):
    st, batch, _, bound = trained
    gaps = np.abs(np.asarray(potential.members(st, batch.next_ag, batch.goal)
                             - potential.members(st, batch.ag, batch.goal)))
    # The penalty is soft: at the optimum a step overshoots b by the slack at which the
    # quadratic penalty's pull (2λε per pair) balances the push of the states behind it toward
    # the goal, at most ~(N − 1)/(2λ) and typically half of it — an absolute excess, not ∝ b.
    # The penalty is zero below b, so nothing pulls a step back before it reaches b: the median
    # step lies above b by a positive part of the slack, the same absolute excess for b = 1 and
    # b = 0.1 (measured: 0.050 and 0.049 with slack 0.1). A lower bound of b − slack would be
    # vacuous at b = 0.1 (it is 0).
    slack = (N - 1) / (4 * float(st.hparams.lam))
    med = np.median(gaps)
    assert bound + 0.2 * slack < med < bound + slack, (med, bound, slack)
    assert np.quantile(gaps, 0.9) < bound + 2 * slack


def test_rewards(trained):
    st, batch, _, _ = trained
    f = np.asarray(potential.value(st, batch.next_ag, batch.goal))
    fg = np.asarray(potential.value(st, batch.goal, batch.goal))
    np.testing.assert_allclose(np.asarray(potential.reward(st, batch.next_ag, batch.goal)),
                               f - fg, rtol=1e-5, atol=1e-5)
    off = st.replace(config=potential.PotentialConfig(activation=st.config.activation,
                                                      reward_form="official"))
    off = potential.refresh_stats(off, jnp.asarray(f))
    assert float(off.stat_max) == pytest.approx(f.max(), rel=1e-5)
    want = (f - (f.max() + 0.1)) / (2 * (f.std() + 0.1))
    np.testing.assert_allclose(np.asarray(potential.reward(off, batch.next_ag, batch.goal)),
                               want, rtol=1e-4, atol=1e-5)
    scaled = off.replace(config=dataclasses.replace(off.config, reward_form="scaled"))
    np.testing.assert_allclose(  # its own margin 0.3: a cost per step (default_margin)
        np.asarray(potential.reward(scaled, batch.next_ag, batch.goal)),
        (f - fg - 0.3) / (2 * (f.std() + 0.1)), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(potential.reward(scaled, batch.next_ag, batch.goal, 0.0)),
                               (f - fg) / (2 * (f.std() + 0.1)), rtol=1e-4, atol=1e-5)
    # the margin raises the reference point of every form: a constant cost per step
    np.testing.assert_allclose(
        np.asarray(potential.reward(scaled, batch.next_ag, batch.goal, 0.1)),
        (f - fg - 0.1) / (2 * (f.std() + 0.1)), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(
        np.asarray(potential.reward(off, batch.next_ag, batch.goal, jnp.float32(0.3))),
        (f - (f.max() + 0.3)) / (2 * (f.std() + 0.1)), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(potential.reward(st, batch.next_ag, batch.goal, 0.5)),
                               f - fg - 0.5, rtol=1e-5, atol=1e-5)
    # closer to the goal → larger reward (paper form)
    r = np.asarray(potential.reward(st, batch.next_ag, batch.goal))
    _, (i, j, k) = _chain_batch()
    near = np.abs(j - k) == 0
    far = np.abs(j - k) >= 5
    assert r[near].mean() > r[far].mean()


def test_batch_values_are_f_on_the_steps_targets_and_policy_states():
    """The reference's statistics sample: ensemble-mean f after the step, on that step's
    target states (the same noise draw as the step) and on its policy states s."""
    cfg = potential.PotentialConfig(ensemble=3, hidden=(8, 8), activation="tanh")
    hp = potential.PotentialHParams(target_noise=0.3)
    st = potential.init(jax.random.PRNGKey(0), cfg, 2, hp)
    k = jax.random.split(jax.random.PRNGKey(1), 4)
    batch = potential.Batch(*(jax.random.normal(k[i], (16, 2)) for i in range(3)))
    new, _ = potential.train_step(st, batch, k[3])
    vals = np.asarray(potential.batch_values(new, batch, k[3]), np.float64)
    g = np.asarray(batch.goal, np.float64)
    # the step's target states, recovered from its own loss: f_target is their mean value
    _, m = potential.loss(st, st.params, batch, batch.goal + 0.3 * jax.random.normal(
        k[3], (16, 2)))
    sg = g + 0.3 * np.asarray(jax.random.normal(k[3], (16, 2)), np.float64)
    mean_f = lambda a: np.mean([_np_member(new.params, j, np.concatenate([a, g], -1), np.tanh)
                                for j in range(3)], axis=0)
    np.testing.assert_allclose(vals[:16], mean_f(sg), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(vals[16:], mean_f(np.asarray(batch.ag, np.float64)),
                               rtol=1e-4, atol=1e-5)
    before = np.mean([_np_member(st.params, j, np.concatenate([sg, g], -1), np.tanh)
                      for j in range(3)], axis=0)
    assert float(m["f_target"]) == pytest.approx(before.mean(), rel=1e-4, abs=1e-5)
    assert np.max(np.abs(before - vals[:16])) > 1e-6  # the step moved f: "after" is checked


def test_vmap_over_hparams_equals_loop():
    # tanh and a larger Adam eps: with |grad| ~ eps Adam's step is ill-conditioned and float32
    # reassociation under vmap would show as noise unrelated to correctness
    cfg = potential.PotentialConfig(ensemble=2, hidden=(8,), activation="tanh")
    batch, _ = _chain_batch()
    lams = jnp.array([1.0, 25.0, 50.0])
    keys = jax.random.split(jax.random.PRNGKey(4), 3)
    hp = lambda lam: potential.PotentialHParams(lam=lam, lr=1e-2, adam_eps=1e-3)
    init = lambda k, lam: potential.init(k, cfg, 1, hp(lam))
    step = lambda s, k: potential.train_block(s, batch, k, n_steps=3)
    vs, _ = jax.jit(jax.vmap(step))(jax.vmap(init)(keys, lams), keys)
    for n in range(3):
        s, _ = jax.jit(step)(init(keys[n], lams[n]), keys[n])
        for a, b in zip(jax.tree.leaves(s.params), jax.tree.leaves(vs.params), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b[n]), rtol=1e-4, atol=1e-6)


def test_bad_input_raises():
    st = potential.init(jax.random.PRNGKey(0), potential.PotentialConfig(hidden=(4,)), 2)
    with pytest.raises(ValueError, match="last axis"):
        potential.value(st, jnp.zeros((3, 3)), jnp.zeros((3, 3)))
    with pytest.raises(ValueError, match="reward_form"):
        potential.PotentialConfig(reward_form="x")
