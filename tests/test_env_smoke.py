"""Per-env CPU smoke runs of the trainer with the official preset (slow): two rounds of the real
schedule on tiny networks — round 0 collects random-action episodes (seed steps), round 1
proposes the first goals from the pool they filled, collects on them and makes the first SAC
updates. Checked: the curriculum pool fills with trajectories that moved past the env's
`moved_threshold`, the proposed goals (`TrainState.goals`) are states of those trajectories away
from the initial goals, and every goal stays in the env's goal space (the episode goals in the
goal-clip box: the push goals' z in [0.0147, 0.0148])."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from envs_mjx.ant_maze import U_LAYOUT
from outpace_jax import curriculum
from outpace_jax.config import TrainConfig, cpu_smoke
from outpace_jax.trainer import Program, Runner, horizon, schedule

# Episodes per round; round 0's are random (seed steps) and fill the pool. A random Ant episode
# moves past 0.2 in ≈ 95% of episodes, so the Ant's two rounds are the reference's 4000 seed
# steps (2 × 7 × 300; round 1 random too, so the policy rollout is not compiled, and SAC
# starts at its end). A random Sawyer episode pushes the peg past 0.02 in ≈ 3% of episodes
# (docs/results/moved_threshold.md): the reference's 2000 seed steps (10 episodes) fill the pool
# in about one run in four, 128 random episodes miss with probability 0.97¹²⁸ ≈ 2%.
EPISODES = {"AntUMaze": 7, "SawyerPegPush": 128, "SawyerPegPickPlace": 128}


def smoke_config(env: str) -> TrainConfig:
    """The official preset with the test-sized networks of tests/test_trainer.py; seed steps,
    f_φ / meta-NML cadence and thresholds stay the env's own."""
    e = EPISODES[env]
    base = cpu_smoke(TrainConfig(env=env, preset="official", seed=0))
    return dataclasses.replace(
        base, num_envs=e, total_env_steps=2 * e * horizon(base), utd=0.01, batch_size=32,
        sac_hidden=(32, 32), f_hidden=(16,), f_ensemble=2, f_batch=32, cnml_hidden=(32,),
        cnml_points=16, cnml_outer_points=32, cnml_context_points=64, cnml_first_epochs=1,
        num_outcomes=16, eval_episodes=2)


@pytest.mark.slow
@pytest.mark.parametrize("env", list(EPISODES))
def test_pool_fills_and_goals_leave_the_start(env: str) -> None:
    config = smoke_config(env)
    runner = Runner(Program(config))
    prog = runner.program
    threshold = prog.c.moved_threshold
    low, high = (np.asarray(b) for b in (prog.env.goal_low, prog.env.goal_high))
    state = runner.init(jax.random.PRNGKey(config.seed), prog.default_hparams())
    goals0 = np.asarray(state.goals)  # the start achieved goals of K resets
    plans = [schedule(config, r) for r in range(2)]
    assert plans[0].random_actions and not plans[0].propose
    assert plans[1].propose and plans[1].sac_updates > 0

    state, m0 = runner.train_round(state, plans[0])
    pool = jax.device_get(state.pool)  # what round 1 proposes from (the state is donated)
    np.testing.assert_array_equal(np.asarray(state.goals), goals0)
    state, m1 = runner.train_round(state, plans[1])
    goals = np.asarray(state.goals)
    for m in (m0, m1):
        for k, v in m.items():
            assert np.all(np.isfinite(np.asarray(v))), k
    assert "sac/critic_loss" in m1 and "curriculum/cost" in m1

    # The pool holds trajectories, and only ones that moved past the env's threshold.
    assert pool.valid.sum() >= 1, f"no random episode of {env} moved more than {threshold}"
    moved = np.linalg.norm(pool.ag[:, -1] - pool.ag[:, 0], axis=-1)
    assert np.all(moved[pool.valid] > threshold), moved[pool.valid]

    # Every proposed goal is a candidate state of one of those trajectories, and they left the
    # initial goals: the farthest lies beyond the threshold from all of them.
    cands = np.asarray(curriculum.candidate_states(pool, prog.candidate_stride))[pool.valid]
    cands = cands.reshape(-1, cands.shape[-1])
    for g in goals:
        assert np.any(np.all(cands == g[None], axis=-1)), g
    away = np.linalg.norm(goals[:, None] - goals0[None], axis=-1).min(axis=1)
    assert away.max() > threshold, away
    assert float(m1["train/goal_from_start"]) > float(m0["train/goal_from_start"])

    # Goal space: proposals are reachable states (a pegHead resting on the table sits its
    # contact's penetration, ≈ 0.1 mm, below the bounds' z = 0.015); the episode goals of both
    # rounds, in the main buffer's curriculum part, are inside the clip box (for pick&place
    # unbounded, as in the reference).
    assert np.all(goals >= low - 1e-3) and np.all(goals <= high + 1e-3), goals
    if env == "AntUMaze":
        assert np.all(np.asarray(U_LAYOUT.is_free(goals))), goals
    main = jax.device_get(state.main)
    stored = main.goal[: int(main.size)]
    # float32 bounds: the clip's own precision (0.0148 rounds up in float32)
    clip_low, clip_high = (np.asarray(b, np.float32) for b in prog.c.goal_clip or (low, high))
    assert np.all(stored >= clip_low) and np.all(stored <= clip_high), (stored.min(0),
                                                                        stored.max(0))
    if env == "SawyerPegPush":
        z = stored[:, 2]
        assert np.all((z >= np.float32(0.0147)) & (z <= np.float32(0.0148))), z
