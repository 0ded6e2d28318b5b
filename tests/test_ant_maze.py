"""Tests of the MJX ant U maze (envs_mjx/ant_maze.py).

CPU MJX is slow for the ant (REFERENCE §3), so one jitted, vmapped `lax.scan` rollout of E envs × T
steps is compiled once (module fixture) and reused by every test; the reference behaviour comes
from native C MuJoCo running the reference physics (`preset="official"`: RK4, every geom
colliding, default solver), which is cheap on a CPU.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs_mjx
from envs_mjx import ant_maze
from envs_mjx.maze_layout import U_MAZE, MazeLayout

E, T = 16, 300
N_REF = 32  # native reference episodes

# An open-loop gait (period 12 env steps, fixed phases, in the actuator order) that walks the
# ant ≈ 1 unit per 100 steps; found by a search over phases in native MuJoCo.
_PERIOD = 12
_PHASES = np.array([0.6386, 0.2811, 4.9405, 4.2302, 5.9503, 1.9126, 3.1102, 4.9432])


def gait(horizon: int = T) -> np.ndarray:
    """The fixed torque sequence [horizon, 8]."""
    t = np.arange(horizon, dtype=np.float64)[:, None]
    return np.sin(2 * np.pi * t / _PERIOD + _PHASES[None, :]).astype(np.float32)


@pytest.fixture(scope="module")
def env():
    return envs_mjx.make("AntUMaze")


@pytest.fixture(scope="module")
def reset_fn(env):
    return jax.jit(jax.vmap(env.reset_with_goal))


@pytest.fixture(scope="module")
def rollout(env):
    return make_rollout(env)


def make_rollout(env):
    """rollout(state [E], actions [T, E, 8]) -> traj dict of [T, E, ...] arrays."""

    @jax.jit
    def run(state, actions):
        def body(s, a):
            s = jax.vmap(env.step)(s, a)
            ps = s.pipeline_state
            out = {
                "qpos": ps.qpos,
                "up": ps.xmat[:, 1, 2, 2],  # torso z-axis · world z (< 0: flipped)
                "obs": s.obs,
                "ag": s.info["achieved_goal"],
                "goal": s.info["goal"],
                "success": s.info["success"],
                "reward": s.reward,
                "t": s.info["t"],
                "nan_physics": s.metrics["nan_physics"],
            }
            return s, out

        return jax.lax.scan(body, state, actions)[1]

    return lambda state, actions: jax.tree.map(np.asarray, run(state, actions))


def _keys(seed: int, n: int = E) -> jax.Array:
    return jax.random.split(jax.random.key(seed), n)


@pytest.fixture(scope="module")
def gait_traj(env, reset_fn, rollout):
    goals = jnp.tile(env.final_goal[None, :], (E, 1))
    state = reset_fn(_keys(0), goals)
    acts = jnp.tile(jnp.asarray(gait())[:, None, :], (1, E, 1))
    return state, rollout(state, acts)


@pytest.fixture(scope="module")
def wall_traj(env, wall_traj_inputs, rollout):
    """(goals [E, 2], traj) of `wall_traj_inputs`."""
    state, acts = wall_traj_inputs
    return np.asarray(state.info["goal"]), rollout(state, acts)


@pytest.fixture(scope="module")
def wall_traj_inputs(env, reset_fn):
    """Random starts all over the free space thrown at the walls (1–5 units/s), random goals,
    uniform actions in envs 1–7 and bang-bang in 8–15; env 0 starts from a NaN state.
    Returns (state [E], actions [T, E, 8])."""
    rng = np.random.default_rng(7)
    layout = MazeLayout.parse(U_MAZE)
    xy = []
    while len(xy) < E:
        p = rng.uniform(-2, 10, 2).astype(np.float32)
        if bool(layout.is_free(p, 0.7)):
            xy.append(p)
    xy = np.stack(xy)
    ang = rng.uniform(0, 2 * np.pi, E)
    vel = rng.uniform(1, 5, E)[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    goals = rng.uniform(-2, 10, (E, 2)).astype(np.float32)
    state = reset_fn(_keys(1), jnp.asarray(goals))
    ps = state.pipeline_state
    qpos = ps.qpos.at[:, :2].set(jnp.asarray(xy)).at[0].set(jnp.nan)
    qvel = ps.qvel.at[:, :2].set(jnp.asarray(vel, jnp.float32)).at[0].set(jnp.nan)
    state = state.replace(pipeline_state=ps.replace(qpos=qpos, qvel=qvel))
    acts = rng.uniform(-1, 1, (T, E, 8)).astype(np.float32)
    acts[:, 8:] = np.sign(acts[:, 8:])
    return state, jnp.asarray(acts)


def native_reference(seeds, horizon: int = T) -> dict[str, np.ndarray]:
    """The gait in native MuJoCo with the reference physics: final torso (x, y, z, up) per seed."""
    cfg = ant_maze.AntUMazeConfig(**ant_maze.OFFICIAL)
    m = mujoco.MjModel.from_xml_string(ant_maze.ant_maze_xml(cfg))
    d = mujoco.MjData(m)
    acts = gait(horizon).astype(np.float64)
    xy100, final = [], []
    for s in seeds:
        rng = np.random.default_rng(s)
        mujoco.mj_resetData(m, d)
        d.qpos[:] = m.qpos0 + rng.uniform(-0.1, 0.1, m.nq)
        d.qvel[:] = 0.1 * rng.standard_normal(m.nv)
        for t in range(horizon):
            d.ctrl[:] = acts[t]
            for _ in range(cfg.frame_skip):
                mujoco.mj_step(m, d)
            if t == 99:
                xy100.append(d.qpos[:2].copy())
        final.append(np.r_[d.qpos[:3], d.xmat[1][8]])
    return {"xy100": np.array(xy100), "final": np.array(final)}


# ---- static facts -------------------------------------------------------------------------------
def test_registry_and_config_errors():
    assert "AntUMaze" in envs_mjx.names()
    with pytest.raises(ValueError, match="bogus"):
        envs_mjx.make("AntUMaze", bogus=1)
    with pytest.raises(ValueError, match="integrator"):
        envs_mjx.make("AntUMaze", integrator="verlet")
    with pytest.raises(ValueError, match="preset"):
        envs_mjx.make("AntUMaze", preset="nope")
    official = envs_mjx.make("AntUMaze", preset="official")
    assert official.config.integrator == "rk4" and official.config.frame_skip == 5


def test_spec(env):
    s = env.spec
    assert (s.obs_size, s.action_size, s.goal_size) == (29, 8, 2)
    assert env.observation_size == 33
    assert (s.horizon, s.success_radius, s.final_goal) == (300, 1.0, (0.0, 8.0))
    assert (s.goal_low, s.goal_high) == ((-2.0, -2.0), (10.0, 10.0))
    assert env.config.timestep * env.config.frame_skip == pytest.approx(0.05)
    m = env.mj_model
    assert m.actuator_gear[:, 0].tolist() == [30.0] * 8
    assert m.actuator_ctrlrange.tolist() == [[-1.0, 1.0]] * 8
    np.testing.assert_allclose(m.qpos0, [0, 0, 0.75, 1] + [0] * 11)
    hinge = m.jnt_range[1:]
    deg = np.deg2rad
    for k in range(4):  # per leg: hip ±30°, ankle [30°, 70°] or [−70°, −30°]
        np.testing.assert_allclose(hinge[2 * k], [-deg(30), deg(30)], rtol=1e-6)
        lo, hi = sorted(abs(hinge[2 * k + 1]))
        np.testing.assert_allclose([lo, hi], [deg(30), deg(70)], rtol=1e-6)


def test_walls_match_layout(env):
    """The 4 planes + merged box bound exactly the layout's free space."""
    layout = MazeLayout.parse(U_MAZE)
    m = env.mj_model
    planes = [g for g in range(m.ngeom) if m.geom(g).name.startswith("wall_plane")]
    boxes = [g for g in range(m.ngeom) if m.geom(g).name.startswith("wall_box")]
    assert len(planes) == 4 and len(boxes) == 1
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    pts = np.random.default_rng(0).uniform(-3, 11, (4000, 2))
    free = np.ones(len(pts), bool)
    for g in planes:
        normal = d.geom_xmat[g].reshape(3, 3)[:, 2]
        free &= (pts - d.geom_xpos[g][:2]) @ normal[:2] >= 0
    for g in boxes:
        c, h = d.geom_xpos[g][:2], m.geom_size[g][:2]
        free &= ~np.all(np.abs(pts - c) < h, axis=1)
    np.testing.assert_array_equal(free, np.asarray(layout.is_free(pts.astype(np.float32))))
    assert np.all(m.geom_size[boxes[0]][2] == ant_maze.WALL_HALF_HEIGHT)


def test_contact_filtering(env):
    """Only torso + lower legs pair with floor and walls; ant geoms never pair with each other."""
    m = env.mj_model
    world = [g for g in range(m.ngeom) if m.geom_bodyid[g] == 0]
    ant = [g for g in range(m.ngeom) if m.geom_bodyid[g] != 0]
    pairs = set()
    for i in range(m.ngeom):
        for j in range(i + 1, m.ngeom):
            if (m.geom_contype[i] & m.geom_conaffinity[j]) or (
                m.geom_contype[j] & m.geom_conaffinity[i]
            ):
                pairs.add((i, j))
    touching = {m.geom(g).name for g in ant if any(g in p for p in pairs)}
    assert touching == {"torso_geom"} | {f"ankle_{k}_geom" for k in range(1, 5)}
    assert all((i in world) != (j in world) for i, j in pairs)
    assert len(pairs) == 5 * len(world)


# ---- behaviour ----------------------------------------------------------------------------------
def test_reset_obs_layout(env, gait_traj):
    state, _ = gait_traj
    obs = np.asarray(state.obs)
    ps = state.pipeline_state
    assert obs.shape == (E, 33)
    np.testing.assert_array_equal(obs[:, :15], np.asarray(ps.qpos))
    np.testing.assert_array_equal(obs[:, 15:29], np.asarray(ps.qvel))
    np.testing.assert_array_equal(obs[:, 29:31], np.asarray(ps.qpos)[:, :2])
    np.testing.assert_array_equal(obs[:, 31:], np.tile([[0.0, 8.0]], (E, 1)))
    noise = np.asarray(ps.qpos) - env.mj_model.qpos0[None, :]
    assert np.all(np.abs(noise) <= 0.1 + 1e-6) and noise.std() > 0.03
    assert 0.05 < np.asarray(ps.qvel).std() < 0.15


def test_gait_moves_torso(gait_traj):
    state, traj = gait_traj
    start = np.asarray(state.pipeline_state.qpos)[:, :2]
    disp = np.linalg.norm(traj["qpos"][-1, :, :2] - start, axis=1)
    assert np.median(disp) > 1.0, disp
    assert np.all(np.isfinite(traj["obs"]))


def assert_matches_native_gait(traj):
    """The gait's displacement after 100 and 300 steps agrees with native MuJoCo running the
    reference physics, and flips stay rare."""
    ref = native_reference(range(1000, 1000 + N_REF))
    mjx_final = traj["qpos"][-1, :, :2]
    mjx_100 = traj["qpos"][99, :, :2]
    for ref_xy, ours in ((ref["xy100"], mjx_100), (ref["final"][:, :2], mjx_final)):
        # means of the displacement vector and of its length agree within ≈ 3 standard errors
        se = np.sqrt(ref_xy.var(0) / len(ref_xy) + ours.var(0) / len(ours))
        assert np.all(np.abs(ref_xy.mean(0) - ours.mean(0)) < 3 * se + 0.1), (ref_xy, ours)
        rl, ol = np.linalg.norm(ref_xy, axis=1), np.linalg.norm(ours, axis=1)
        se_l = np.sqrt(rl.var() / len(rl) + ol.var() / len(ol))
        assert abs(rl.mean() - ol.mean()) < 3 * se_l + 0.1, (rl.mean(), ol.mean())
    assert np.sum(ref["final"][:, 3] < 0) <= 2
    assert np.sum(traj["up"][-1] < 0) <= 2


def test_gait_matches_native_reference(gait_traj):
    """Task-level faithfulness of the fast physics (Euler at dt 0.00625 × 8, filtered contacts,
    4 Newton iterations, 8 contact slots) to the reference (RK4 at 0.01 × 5, all contacts, default
    solver): same walking direction and distance after 100 and 300 steps, and flips stay rare
    (native, 128 episodes of 300 steps: RK4 0.8%, this Euler 3.1%). Euler at the reference's
    0.01 flips the ant in ≈ 10% of 100-step gait episodes, hence the smaller timestep."""
    assert_matches_native_gait(gait_traj[1])


def test_env_in_batch_equals_env_in_other_batch(env, rollout, wall_traj_inputs, wall_traj,
                                                gait_traj):
    """No env's state leaks into another's: a batch whose rows 0–7 come from the wall batch
    (random starts, goals and actions; env 0 starts from NaN and is reset inside `step`) and
    rows 8–15 from the gait batch reproduces both, row for row, bit for bit.

    Rows keep their positions: XLA's CPU kernels round a row's arithmetic differently at
    another position in the batch (measured: a shuffled batch differs by 1 ulp from step 0,
    and the ant's contacts make that chaotic), and stepping one env without vmap compiles
    other code again; at a fixed position only the other rows' contents change."""
    w_state, w_acts = wall_traj_inputs
    g_state, g_traj = gait_traj
    _, w_traj = wall_traj
    top = np.arange(E) < E // 2
    mixed = jax.tree.map(
        lambda a, b: jnp.where(top.reshape((E,) + (1,) * (a.ndim - 1)), a, b), w_state, g_state)
    g_acts = jnp.tile(jnp.asarray(gait())[:, None, :], (1, E, 1))
    acts = jnp.where(top[None, :, None], w_acts, g_acts)
    out = rollout(mixed, acts)
    for k in w_traj:
        np.testing.assert_array_equal(out[k][:, top], w_traj[k][:, top], err_msg=k)
        np.testing.assert_array_equal(out[k][:, ~top], g_traj[k][:, ~top], err_msg=k)
    assert out["nan_physics"][-1, 0] == 1.0  # the NaN env was there, and reset alone
    assert not np.allclose(w_traj["obs"][-1, ~top], g_traj["obs"][-1, ~top])  # rows differ


def test_torso_stays_in_free_space(wall_traj):
    """Thrown at the walls with random actions, the torso centre never gets closer to a wall than
    its radius minus a small soft-contact penetration."""
    _, traj = wall_traj
    xy = traj["qpos"][:, :, :2].reshape(-1, 2)
    layout = MazeLayout.parse(U_MAZE)
    assert np.all(np.asarray(layout.is_free(xy, ant_maze.TORSO_RADIUS - 0.05)))
    # the throws do reach the walls: some torso gets within a leg's length of one
    assert not np.all(np.asarray(layout.is_free(xy, 1.0)))


def test_no_nan_and_nan_reset(wall_traj):
    goals, traj = wall_traj
    for k in ("qpos", "obs", "reward", "up"):
        assert np.all(np.isfinite(traj[k])), k
    # env 0 started from NaN: reset at its first step, counted once, goal and clock kept
    np.testing.assert_array_equal(traj["nan_physics"][-1], [1.0] + [0.0] * (E - 1))
    assert np.all(traj["nan_physics"][0, 1:] == 0) and traj["nan_physics"][0, 0] == 1
    assert np.linalg.norm(traj["qpos"][0, 0, :2]) < 0.3
    np.testing.assert_array_equal(traj["goal"][:, 0], np.tile(goals[0], (T, 1)))
    np.testing.assert_array_equal(traj["t"][:, 0], np.arange(1, T + 1))


def test_success_flag_and_reward(env, wall_traj, gait_traj):
    _, traj = wall_traj
    np.testing.assert_array_equal(traj["ag"], traj["qpos"][..., :2])
    dist = np.linalg.norm(traj["ag"] - traj["goal"], axis=-1)
    np.testing.assert_array_equal(traj["success"], (dist <= 1.0).astype(np.float32))
    np.testing.assert_array_equal(traj["reward"], traj["success"] - 1.0)
    state, _ = gait_traj
    one = jax.tree.map(lambda x: x[0], state.replace(pipeline_state=None))
    ag = one.info["achieved_goal"]
    assert float(env.with_goal(one, ag + jnp.array([0.0, 0.999])).info["success"]) == 1.0
    assert float(env.with_goal(one, ag + jnp.array([0.0, 1.001])).info["success"]) == 0.0


def test_auto_reset_keeps_structure(env, reset_fn):
    """base.auto_reset mixes fresh starts into a batch: the extra info/metrics keys line up."""
    goals = jnp.zeros((E, 2))
    state = reset_fn(_keys(3), goals)
    state = state.replace(
        done=jnp.arange(E, dtype=jnp.float32) % 2,
        metrics={**state.metrics, "nan_physics": jnp.ones((E,))},
    )
    new_goals = jnp.full((E, 2), 5.0)
    out = jax.jit(lambda s, k, g: envs_mjx.auto_reset(env, s, k, g))(
        state, jax.random.key(4), new_goals
    )
    odd = np.arange(E) % 2 == 1
    np.testing.assert_array_equal(np.asarray(out.info["goal"])[odd], 5.0)
    np.testing.assert_array_equal(np.asarray(out.info["goal"])[~odd], 0.0)
    np.testing.assert_array_equal(np.asarray(out.metrics["nan_physics"]), (~odd).astype(float))
    assert out.info["rng"].dtype == jnp.uint32 and out.info["rng"].shape == (E, 2)


@pytest.mark.slow
def test_warp_impl_matches_jax(env, reset_fn, gait_traj):
    """Preset "warp" (MuJoCo Warp through MJX; here its CPU backend) is the same env: from the
    same starts it follows the MJX-JAX trajectory until the feet touch (then the contact sets
    differ: Warp keeps each active contact, JAX its 8 fixed slots; chaos after), the gait matches
    the native reference over 300 steps, a NaN start is reset, and base.auto_reset picks per
    env while the contact pool shared by all envs stays whole."""
    pytest.importorskip("warp")
    warp_env = envs_mjx.make("AntUMaze", preset="warp", naconmax=16 * E)
    goals = jnp.tile(warp_env.final_goal[None, :], (E, 1))
    state = jax.jit(jax.vmap(warp_env.reset_with_goal))(_keys(0), goals)
    np.testing.assert_array_equal(state.obs, gait_traj[0].obs)
    ps = state.pipeline_state
    nan_start = state.replace(
        pipeline_state=ps.replace(qpos=ps.qpos.at[0].set(jnp.nan), qvel=ps.qvel.at[0].set(jnp.nan))
    )
    acts = jnp.tile(jnp.asarray(gait())[:, None, :], (1, E, 1))
    run = make_rollout(warp_env)
    traj = run(state, acts)
    # the ants fall onto their feet during the first 3 env steps: same model, same numbers
    np.testing.assert_allclose(traj["qpos"][:3], gait_traj[1]["qpos"][:3], atol=1e-4)
    assert np.all(np.isfinite(traj["obs"]))
    assert_matches_native_gait(traj)

    nan_traj = run(nan_start, acts[:3])
    np.testing.assert_array_equal(nan_traj["nan_physics"][-1], [1.0] + [0.0] * (E - 1))
    assert np.all(np.isfinite(nan_traj["qpos"]))

    moved = jax.jit(jax.vmap(warp_env.step))(state, acts[0])
    moved = moved.replace(done=jnp.arange(E, dtype=jnp.float32) % 2)
    out = envs_mjx.auto_reset(warp_env, moved, jax.random.key(5), jnp.zeros((E, 2)))
    odd = np.arange(E) % 2 == 1
    np.testing.assert_array_equal(out.obs[~odd], moved.obs[~odd])
    np.testing.assert_array_equal(out.info["goal"][odd], 0.0)
    assert not np.allclose(out.obs[odd], moved.obs[odd])
    shared = out.pipeline_state._impl.contact__pos
    np.testing.assert_array_equal(shared, moved.pipeline_state._impl.contact__pos)
