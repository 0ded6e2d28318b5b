"""The goal envs under brax's wrappers and trainers, and under this package's own batch path.

brax's wrappers own `info["steps"]`, `info["truncation"]` and the `metrics` entries they add; the
env must carry those through untouched, or EpisodeWrapper double-counts steps (episodes of T/2)
and EvalWrapper's `lax.scan` sees a different carry structure after one step.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training

import envs_mjx
from envs_mjx import brax_compat

T = 20  # a short horizon keeps the rollouts cheap; the counting logic does not depend on T
E = 4


@pytest.fixture(scope="module")
def env():
    return envs_mjx.make("PointUMaze", horizon=T)


def _actions(n):
    # Fixed pseudo-random actions inside the box, so the physics moves.
    a = np.random.default_rng(0).uniform(-1.0, 1.0, (n, E, 2)).astype(np.float32)
    a[..., 1] *= 0.25
    return jnp.asarray(a)


def _brax_keys(seed):
    # brax's EpisodeWrapper reads the batch shape as rng.shape[:-1]: raw uint32 keys [E, 2].
    return jax.random.split(jax.random.PRNGKey(seed), E)


def test_brax_wrap_full_length_episodes_and_auto_reset(env):
    wenv = brax_training.wrap(env, episode_length=env.horizon)
    n = 2 * T + 3

    def roll(keys, actions):
        s0 = wenv.reset(keys)

        def body(s, a):
            s = wenv.step(s, a)
            return s, (s.done, s.obs, s.info["goal"], s.info["t"], s.info["steps"])

        return s0, jax.lax.scan(body, s0, actions)[1]

    with jax.numpy_rank_promotion("allow"):  # brax's wrappers rely on implicit broadcasting
        s0, (done, obs, goal, t, steps) = jax.device_get(
            jax.jit(roll)(_brax_keys(0), _actions(n))
        )
    # done exactly at steps T and 2T (1-based): full-length episodes, not T/2.
    expect = np.zeros(n, np.float32)
    expect[[T - 1, 2 * T - 1]] = 1.0
    np.testing.assert_array_equal(done, np.broadcast_to(expect[:, None], (n, E)))
    np.testing.assert_array_equal(t[:, 0], np.r_[np.arange(1, T + 1), np.arange(1, T + 1), 1, 2, 3])
    np.testing.assert_array_equal(steps[:, 0], t[:, 0])  # brax's counter agrees with ours
    # Auto-reset: a done step returns the first obs (start and goal), the goal stays the env's.
    for i in (T - 1, 2 * T - 1):
        np.testing.assert_array_equal(obs[i], s0.obs)
    assert not np.array_equal(obs[T - 2], s0.obs)  # the physics did move before the reset
    np.testing.assert_array_equal(goal, np.broadcast_to(env.final_goal, (n, E, 2)))
    np.testing.assert_array_equal(obs[..., -2:], goal)


def test_brax_eval_wrapper_scans_a_full_episode(env):
    """brax's evaluator: EvalWrapper adds metrics["reward"]; a step that rebuilt `metrics` broke
    the scan carry (the failure of sac.train's first evaluation)."""
    ev = brax_training.EvalWrapper(brax_training.wrap(env, episode_length=env.horizon))
    n = T + 2

    def roll(keys, actions):
        s = ev.reset(keys)
        s, rewards = jax.lax.scan(lambda s, a: (ev.step(s, a), s.reward), s, actions)
        return s.info["eval_metrics"], s.metrics, rewards

    with jax.numpy_rank_promotion("allow"):
        em, metrics, rewards = jax.device_get(
            jax.jit(roll)(_brax_keys(1), _actions(n))
        )
    assert set(metrics) == {"nan_actions", "reward"}
    np.testing.assert_array_equal(em.episode_steps, T)  # counted until the first done, at T
    np.testing.assert_array_equal(em.active_episodes, 0.0)
    assert np.all(em.episode_metrics["reward"] <= 0) and np.all(em.episode_metrics["reward"] >= -T)


def test_own_vmap_auto_reset_full_length_and_goals_kept(env):
    """envs_mjx's own batch path: vmap(step) then auto_reset with the caller's goals."""
    goals = jnp.asarray([[0.0, 8.0], [8.0, 0.0], [8.0, 8.0], [4.0, 0.0]], jnp.float32)
    n = 2 * T + 3

    def roll(keys, actions, key):
        s0 = jax.vmap(env.reset_with_goal)(keys, goals)

        def body(carry, a):
            s, k = carry
            k, kr = jax.random.split(k)
            nxt = jax.vmap(env.step)(s, a)
            s = envs_mjx.auto_reset(env, nxt, kr, goals)
            return (s, k), (nxt.done, nxt.info["t"], s.info["t"], s.info["goal"], s.obs)

        return jax.lax.scan(body, (s0, key), actions)[1]

    done, t_step, t_after, goal, obs = jax.device_get(
        jax.jit(roll)(jax.random.split(jax.random.key(2), E), _actions(n), jax.random.key(3))
    )
    expect = np.zeros(n, np.float32)
    expect[[T - 1, 2 * T - 1]] = 1.0
    np.testing.assert_array_equal(done, np.broadcast_to(expect[:, None], (n, E)))
    np.testing.assert_array_equal(
        t_step[:, 0], np.r_[np.arange(1, T + 1), np.arange(1, T + 1), 1, 2, 3]
    )
    np.testing.assert_array_equal(t_after[[T - 1, 2 * T - 1]], 0)  # fresh episodes start at 0
    np.testing.assert_array_equal(goal, np.broadcast_to(goals, (n, E, 2)))
    np.testing.assert_array_equal(obs[..., -2:], goal)
    # A fresh start after each auto-reset: near the origin again.
    assert np.all(np.abs(obs[[T - 1, 2 * T - 1], :, :2]) <= 0.1)


def test_device_put_replicated_shim():
    devices = jax.local_devices()[:2]
    out = brax_compat.device_put_replicated({"a": jnp.arange(3.0), "b": jnp.float32(2)}, devices)
    assert out["a"].shape == (len(devices), 3) and out["b"].shape == (len(devices),)
    np.testing.assert_array_equal(out["a"], np.tile(np.arange(3.0), (len(devices), 1)))
    assert {s.device for s in out["a"].addressable_shards} == set(devices)
    with pytest.raises(ValueError, match="devices"):
        brax_compat.device_put_replicated(jnp.zeros(2), [])


@pytest.mark.slow
def test_brax_sac_train_runs_and_returns_a_policy():
    """brax's own SAC trainer on PointUMaze (3,000 env steps, tiny nets, one device)."""
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac_train

    brax_compat.install()
    env = envs_mjx.make("PointUMaze")
    progress = []
    with jax.numpy_rank_promotion("allow"):  # brax's normaliser broadcasts [B, obs] - [obs]
        make_policy, params, _ = sac_train.train(
            environment=env, num_timesteps=3000, episode_length=env.horizon, num_envs=8,
            num_eval_envs=4, batch_size=32, min_replay_size=200, max_replay_size=4000,
            num_evals=2, max_devices_per_host=1, seed=0,
            network_factory=functools.partial(sac_networks.make_sac_networks,
                                              hidden_layer_sizes=(16, 16)),
            progress_fn=lambda step, m: progress.append((step, m)),
        )
        obs = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), 3)).obs
        action, _ = make_policy(params, deterministic=True)(obs, jax.random.key(1))
    assert [s for s, _ in progress][0] == 0 and progress[-1][0] >= 3000
    for _, m in progress:  # every evaluation ran full episodes of rewards in [−T, 0]
        assert -env.horizon <= float(m["eval/episode_reward"]) <= 0
    assert action.shape == (3, 2) and np.all(np.isfinite(action))
    assert np.all(np.abs(np.asarray(action)) <= 1.0)
