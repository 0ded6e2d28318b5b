"""Sawyer peg envs: scripted episodes prove the physics does the task (grasp friction, carrying,
pushing, walls); contract checks (shapes, determinism, success radius, reset law).

One jitted MJX rollout of a small batch (scripted pick&place, scripted push, a push into the wall,
random actions) is compiled once and shared. Independent references: the same actions replayed
in native MuJoCo, and native-MuJoCo episodes in the reference's contact geometry
(`REFERENCE_PHYSICS`: pad boxes vs peg box, box-on-plane table, default solver).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from envs_mjx import sawyer_peg
from envs_mjx.sawyer_peg import REFERENCE_PHYSICS, TWO_SUBSTEPS, SawyerPegConfig, SawyerPegEnv

T = 200
PP, PUSH, WALL, RANDOM = 0, 1, 2, 3
GOAL_PP = np.array([-0.3, 0.4, 0.2], np.float32)
GOAL_PUSH = np.array([-0.3, 0.4, 0.02], np.float32)
GOAL_WALL = np.array([0.3, 0.1, 0.02], np.float32)  # y beyond the wall at 0.21
HEAD_TO_GRASP = np.asarray(sawyer_peg.PEG_GRASP) - np.asarray(sawyer_peg.PEG_HEAD)


def scripted_action(obs, t, mode, goal, noise, xp):
    """Scripted policies, written once for numpy (`xp=np`) and jax (`xp=jnp`).

    obs: [13] policy obs (hand xyz, opening, pegHead xyz, ag, goal); t: step; mode: PP | PUSH |
    WALL | RANDOM; goal: [3]; noise: [4] uniform actions for RANDOM → action [4].
    PP/PUSH: above the grasp site, descend with the gripper open, close, then carry the head to
    the goal (PUSH keeps the hand at its lowest, so the peg slides on the table all the way).
    WALL: the closed gripper lands behind (+y of) the peg and pushes it along −y to the goal's y
    (or into the wall). A pure push along −x is out of reach: the peg's +x end starts at
    x ≥ 0.47 + 0.015 pad half-width, beyond most of the hand's range x ≤ 0.5.
    """
    hand, head = obs[:3], obs[4:7]
    grasp = head + HEAD_TO_GRASP

    def toward(target):
        return xp.clip(0.5 * (target - hand) / 0.01, -1.0, 1.0)

    def cat(xyz, grip):
        return xp.concatenate([xyz, xp.asarray([grip], dtype=xyz.dtype)])

    above = toward(xp.stack([grasp[0], grasp[1], xp.asarray(0.12, grasp.dtype)]))
    down = toward(xp.stack([grasp[0], grasp[1], xp.asarray(0.04, grasp.dtype)]))
    carry = xp.clip(0.5 * (goal - head) / 0.01, -1.0, 1.0)
    drag = xp.concatenate([carry[:2], -xp.ones((1,), carry.dtype)])
    hold = xp.zeros((3,), hand.dtype)
    grab = xp.where(
        t < 30,
        cat(above, -1.0),
        xp.where(t < 50, cat(down, -1.0), xp.where(t < 65, cat(hold, 1.0), cat(carry, 1.0))),
    )
    grab_drag = xp.where(t < 65, grab, cat(drag, 1.0))
    # closed pads: a block whose −y face is 0.01 below the hand point in y
    behind_y = head[1] + 0.015 + 0.01 + 0.01
    wx = head[0] + 0.1
    w_above = toward(xp.stack([wx, behind_y, xp.asarray(0.12, head.dtype)]))
    w_down = toward(xp.stack([wx, behind_y, xp.asarray(0.04, head.dtype)]))
    w_push = toward(xp.stack([wx, goal[1] + 0.025, xp.asarray(0.04, head.dtype)]))
    wall = xp.where(t < 30, cat(w_above, 1.0), xp.where(t < 50, cat(w_down, 1.0), cat(w_push, 1.0)))
    return xp.where(
        mode == PP, grab, xp.where(mode == PUSH, grab_drag, xp.where(mode == WALL, wall, noise))
    )


MODES = np.array([PP, PP, PUSH, PUSH, WALL, WALL, RANDOM, RANDOM], np.int32)
GOALS = np.stack(
    [GOAL_PP, GOAL_PP, GOAL_PUSH, GOAL_PUSH, GOAL_WALL, GOAL_PUSH, GOAL_PP, GOAL_PP]
)


# Every MJX test runs on the default physics and on the two-substep training option.
PHYSICS = {"default": {}, "two_substeps": TWO_SUBSTEPS}
# How far a peg pushed along the table may bob off its resting height. Measured over the wall
# pushes (native MuJoCo / MJX): reference physics 0.6–0.9 mm, default 0.6 mm, two substeps
# 1.2–1.5 mm / 2.1 mm.
PEG_BOB = {"default": 2e-3, "two_substeps": 3e-3}


@pytest.fixture(scope="module", params=list(PHYSICS))
def physics(request) -> str:
    return request.param


@pytest.fixture(scope="module")
def env(physics) -> SawyerPegEnv:
    return envs_mjx.make("SawyerPegPickPlace", **PHYSICS[physics])


@pytest.fixture(scope="module")
def rollout_fn(env):
    def one(key, goal, mode):
        k_reset, k_noise = jax.random.split(key)
        state = env.reset_with_goal(k_reset, goal)
        noise = jax.random.uniform(k_noise, (T, 4), jnp.float32, -1.0, 1.0)

        def body(state, x):
            t, nz = x
            a = scripted_action(state.obs, t, mode, goal, nz, jnp)
            state = env.step(state, a)
            return state, (state.obs, state.info["success"], a, state.pipeline_state.qpos)

        _, (obs, succ, act, qpos) = jax.lax.scan(body, state, (jnp.arange(T), noise))
        return state.obs, state.pipeline_state.qpos, obs, succ, act, qpos

    return jax.jit(jax.vmap(one))


@pytest.fixture(scope="module")
def batch(rollout_fn):
    keys = jax.random.split(jax.random.PRNGKey(0), len(MODES))
    out = rollout_fn(keys, jnp.asarray(GOALS), jnp.asarray(MODES))
    return keys, jax.tree.map(np.asarray, out)


def first_success(succ: np.ndarray) -> int | None:
    hits = np.nonzero(succ > 0)[0]
    return int(hits[0]) if hits.size else None


def test_scripted_pick_and_place_reaches_goal(batch):
    _, (obs0, _, obs, succ, _, _) = batch
    for i in np.nonzero(MODES == PP)[0]:
        assert first_success(succ[i]) is not None, f"episode {i} never succeeded"
        assert succ[i, -1] == 1.0
        head = obs[i, :, 4:7]
        assert head[:, 2].max() > 0.15  # lifted, not dragged
        np.testing.assert_allclose(head[-1], GOAL_PP, atol=0.05)
        # the closed gripper holds the peg: opening well below open (1.0), above fully closed
        assert 0.25 < obs[i, -1, 3] < 0.5


def test_scripted_push_reaches_goal_on_the_table(batch):
    _, (_, _, obs, succ, _, _) = batch
    for i in np.nonzero(MODES == PUSH)[0]:
        assert first_success(succ[i]) is not None
        assert succ[i, -1] == 1.0
        z = obs[i, :, 6]
        assert z.min() > 0.01 and z.max() < 0.02  # slid on the table all the way


def test_push_from_behind_moves_the_peg_to_the_goal_y(batch, physics):
    _, (obs0, _, obs, _, _, qpos) = batch
    i = np.nonzero(MODES == WALL)[0][1]
    peg = qpos[i, :, 5:8]
    assert obs0[i, 5] - peg[-1, 1] > 0.3  # pushed 0.35–0.45 along −y …
    assert abs(peg[-1, 1] - GOAL_PUSH[1]) < 0.04  # … to the goal's y (momentum: ≈ 2 cm over)
    assert abs(peg[-1, 0] - (obs0[i, 4] + 0.1)) < 0.01  # pushing along y does not move x
    assert np.all(np.abs(peg[:, 2] - 0.015) < PEG_BOB[physics])  # stays on the table


def test_push_from_behind_stops_at_the_wall(batch, physics):
    _, (obs0, _, obs, _, _, qpos) = batch
    i = np.nonzero(MODES == WALL)[0][0]
    peg = qpos[i, :, 5:8]
    y_min = sawyer_peg.WALL_Y[0] + sawyer_peg.PEG_HALF[1]
    # the wall holds: a soft limit, ≈ 5 mm deep under the hand's full push (the reference's
    # soft wall contacts give way too)
    assert peg[:, 1].min() > y_min - 8e-3
    assert peg[-1, 1] < y_min + 2e-3  # and the peg did get pushed all the way to it
    assert abs(peg[-1, 0] - (obs0[i, 4] + 0.1)) < 0.01  # pushing along y does not move x
    assert np.all(np.abs(peg[:, 2] - 0.015) < PEG_BOB[physics])  # stays on the table


def test_random_actions_keep_peg_on_table_inside_walls(batch):
    _, (_, _, obs, _, _, qpos) = batch
    peg = qpos[MODES == RANDOM][:, :, 5:8]
    lim = sawyer_peg.WALL_X - sawyer_peg.PEG_HALF[0]
    assert np.all(np.abs(peg[..., 0]) <= lim + 2e-3)
    assert np.all(peg[..., 1] >= sawyer_peg.WALL_Y[0] + sawyer_peg.PEG_HALF[1] - 2e-3)
    assert np.all(peg[..., 1] <= sawyer_peg.WALL_Y[1] - sawyer_peg.PEG_HALF[1] + 2e-3)
    assert np.all(peg[..., 2] > 0.0)  # never through the table
    assert np.all(np.isfinite(obs))
    hand = obs[MODES == RANDOM][:, :, :3]
    assert np.all(hand >= np.asarray(sawyer_peg.MOCAP_LOW) - 0.02)
    assert np.all(hand <= np.asarray(sawyer_peg.MOCAP_HIGH) + 0.02)


def test_obs_layout_and_gripper_opening_range(env, batch):
    _, (obs0, qpos0, obs, _, _, qpos) = batch
    assert env.observation_size == 13 and obs.shape == (len(MODES), T, 13)
    assert obs.dtype == np.float32
    assert np.all((obs[..., 3] >= 0.0) & (obs[..., 3] <= 1.0))
    np.testing.assert_allclose(obs[..., 7:10], obs[..., 4:7])  # achieved goal = pegHead
    np.testing.assert_allclose(obs[..., 10:13], np.broadcast_to(GOALS[:, None], (len(MODES), T, 3)))
    # independent reading of the layout: hand = hand joints, head = peg joints + (−0.1, 0, 0)
    np.testing.assert_allclose(obs[..., :3], qpos[..., :3], atol=1e-6)
    np.testing.assert_allclose(obs[..., 4:7], qpos[..., 5:8] + np.array([-0.1, 0, 0]), atol=1e-6)
    np.testing.assert_allclose(obs0[:, 3], 1.0, atol=0.01)  # starts open


def test_reset_law(env):
    keys = jax.random.split(jax.random.PRNGKey(3), 64)
    st = jax.jit(jax.vmap(env.reset))(keys)
    obs = np.asarray(st.obs)
    hand0 = np.broadcast_to(np.asarray(sawyer_peg.HAND_INIT, np.float32), (64, 3))
    np.testing.assert_allclose(obs[:, :3], hand0, atol=2e-3)
    peg = np.asarray(st.pipeline_state.qpos)[:, 5:8]
    d = peg[:, :2] - np.array([0.4, 0.8])
    assert np.all(np.abs(d) <= 0.05 + 1e-6) and d.std(axis=0).min() > 0.02
    np.testing.assert_allclose(peg[:, 2], peg[0, 2])  # settled height, same for all
    assert abs(peg[0, 2] - 0.015) < 1e-3
    np.testing.assert_allclose(obs[:, 4:7], peg + np.array([-0.1, 0, 0]), atol=1e-6)
    np.testing.assert_allclose(obs[:, 10:13], np.broadcast_to(GOAL_PP, (64, 3)))
    # consistent kinematics: the peg's site positions moved with the peg
    head_site = np.asarray(st.pipeline_state.site_xpos)[:, env.mj_model.site("pegHead").id]
    np.testing.assert_allclose(head_site, obs[:, 4:7], atol=1e-3)
    np.testing.assert_array_equal(np.asarray(st.pipeline_state.ctrl)[:, :3], hand0)


def test_env_in_batch_equals_env_in_other_batch(rollout_fn, batch):
    """Env i of the batch equals env i moved to another row of a shuffled batch, bit for bit
    (the same compiled program, so the same rounding): no env's state leaks into another's."""
    keys, out = batch
    perm = np.array([5, 2, 7, 0, 3, 6, 1, 4])
    again = jax.tree.map(np.asarray, rollout_fn(keys[perm], jnp.asarray(GOALS[perm]),
                                                jnp.asarray(MODES[perm])))
    inv = np.argsort(perm)
    for a, b in zip(out, again, strict=True):
        np.testing.assert_array_equal(b[inv], a)
    assert not np.allclose(out[2][0], out[2][2])  # rows really differ


def test_success_at_radius(env):
    g = env.final_goal
    u = jnp.asarray([1.0, 2.0, -2.0]) / 3.0
    assert bool(env.is_success(g + 0.0499 * u, g))
    assert bool(env.is_success(g + 0.05 * u * (1 - 1e-6), g))
    assert not bool(env.is_success(g + 0.0501 * u, g))
    head = env.reset(jax.random.PRNGKey(0)).info["achieved_goal"]
    st = env.reset_with_goal(jax.random.PRNGKey(0), head + 0.049 * u)
    assert float(st.info["success"]) == 1.0 and float(st.reward) == 0.0
    st = env.with_goal(st, head + 0.051 * u)
    assert float(st.info["success"]) == 0.0


def test_specs_and_factories():
    push = envs_mjx.make("SawyerPegPush")
    pp = envs_mjx.make("SawyerPegPickPlace")
    assert push.spec.final_goal == (-0.3, 0.4, 0.02)
    assert pp.spec.final_goal == (-0.3, 0.4, 0.2)
    for e in (push, pp):
        assert (e.spec.obs_size, e.spec.action_size, e.spec.goal_size) == (7, 4, 3)
        assert e.spec.horizon == 200 and e.spec.success_radius == 0.05
        assert np.all(np.asarray(e.spec.goal_low) < np.asarray(e.spec.final_goal))
        assert np.all(np.asarray(e.spec.final_goal) < np.asarray(e.spec.goal_high))
        assert abs(e.dt - 0.0125) < 1e-12
        assert e.mj_model.npair == 3 and e.mj_model.nv == 8
    with pytest.raises(ValueError, match="bogus"):
        envs_mjx.make("SawyerPegPush", bogus=1)
    with pytest.raises(ValueError, match="contacts"):
        envs_mjx.make("SawyerPegPush", contacts="mesh")
    with pytest.raises(ValueError, match="frame_skip"):
        SawyerPegConfig(frame_skip=0)
    with pytest.raises(ValueError, match="unknown Sawyer"):
        SawyerPegEnv("SawyerPegStack")


def test_mjx_matches_native_mujoco(env, batch):
    """Replay the MJX actions in native MuJoCo from the same reset state: same task outcome and
    nearly the same trajectory (float32 MJX vs float64 C)."""
    _, (_, qpos0, obs, succ, act, _) = batch
    for i in np.nonzero(MODES != RANDOM)[0]:
        d = env.native_data(qpos0[i])
        nat = np.stack([env.native_step(d, a) for a in act[i]])
        head = nat[:, 4:7]
        nat_succ = np.linalg.norm(head - GOALS[i], axis=-1) <= 0.05
        assert nat_succ[-1] == bool(succ[i, -1])
        np.testing.assert_allclose(nat[:, :3], obs[i, :, :3], atol=0.01)
        np.testing.assert_allclose(head, obs[i, :, 4:7], atol=0.02)


def _native_episode(env: SawyerPegEnv, dxy, mode: int, goal: np.ndarray) -> np.ndarray:
    qpos = env.mj_data0.qpos.copy()
    qpos[5:7] += dxy
    d = env.native_data(qpos)
    raw = sawyer_peg.observe_np(d.qpos)[0]
    heads = []
    for t in range(T):
        obs = np.concatenate([raw, raw[4:7], goal])
        raw = env.native_step(d, scripted_action(obs, t, mode, goal, np.zeros(4), np))
        heads.append(raw[4:7])
    return np.asarray(heads)


@pytest.mark.parametrize("physics", list(PHYSICS))
def test_fast_contacts_keep_reference_contact_outcomes(physics):
    """Native MuJoCo, fast scene (default and two-substep physics) vs the reference's contact
    geometry, default solver and 5 substeps: the scripted episodes succeed in both, first
    successes within a step, pegHead within 5 mm all along the grasp and push episodes (measured:
    1.5 mm default, 3.4 mm two substeps), same end state."""
    fast = SawyerPegEnv("SawyerPegPickPlace", SawyerPegConfig(**PHYSICS[physics]))
    ref = SawyerPegEnv("SawyerPegPickPlace", SawyerPegConfig(**REFERENCE_PHYSICS))
    rng = np.random.default_rng(1)
    for mode, goal in ((PP, GOAL_PP), (PUSH, GOAL_PUSH), (WALL, GOAL_WALL)):
        for _ in range(2):
            dxy = rng.uniform(-0.05, 0.05, 2)
            h_fast = _native_episode(fast, dxy, mode, goal)
            h_ref = _native_episode(ref, dxy, mode, goal)
            np.testing.assert_allclose(h_fast[-1], h_ref[-1], atol=0.01)
            if mode != WALL:
                np.testing.assert_allclose(h_fast, h_ref, atol=5e-3)
                s_fast = first_success(np.linalg.norm(h_fast - goal, axis=-1) <= 0.05)
                s_ref = first_success(np.linalg.norm(h_ref - goal, axis=-1) <= 0.05)
                assert s_fast is not None and s_ref is not None
                assert abs(s_fast - s_ref) <= 1


def test_config_is_frozen():
    cfg = SawyerPegConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.frame_skip = 3  # type: ignore[misc]
