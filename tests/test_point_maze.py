"""Point mazes (envs_mjx.point_maze, envs_mjx.maze_layout) against REFERENCE §1.1.

One jitted, vmapped rollout per maze (`_Rollouts`) is compiled once and reused by every test
that steps the physics; per env and row it either follows scripted corridor waypoints or plays
open-loop actions, so one program covers success, wall, determinism and NaN checks.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs_mjx
from envs_mjx.maze_layout import LAYOUTS, MazeLayout
from envs_mjx.point_maze import MAZES, REFERENCE_PHYSICS

NAMES = ("PointUMaze", "PointNMaze", "PointSpiralMaze")
E = 256  # envs per rollout; half scripted, half open-loop

# ---- REFERENCE §1.1 free space, written out independently of the layout strings -----------------
_FREE = {
    "PointUMaze": ((-2, -2, 10, 10), [(-2, 2, 6, 6)]),
    "PointNMaze": ((-2, -2, 10, 18), [(-2, 2, 6, 6), (2, 10, 10, 14)]),
    "PointSpiralMaze": (
        (-10, -10, 10, 10),
        [(-6, -6, 10, -2), (-6, -6, -2, 6), (-6, 2, 6, 6)],
    ),
}

# Corridor centre-line waypoints to the final goal (REFERENCE §1.1 path descriptions).
_WAYPOINTS = {
    "PointUMaze": [(8, 0), (8, 8), (0, 8)],
    "PointNMaze": [(8, 0), (8, 8), (0, 8), (0, 16), (8, 16)],
    "PointSpiralMaze": [(8, 0), (8, 8), (-8, 8), (-8, -8), (8, -8)],
}
_K = max(len(w) for w in _WAYPOINTS.values())


def spec_free(name: str, xy: np.ndarray) -> np.ndarray:
    (x0, y0, x1, y1), holes = _FREE[name]
    x, y = xy[..., 0], xy[..., 1]
    free = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    for a, b, c, d in holes:
        free &= ~((x > a) & (x < c) & (y > b) & (y < d))
    return free


def _grid(name: str, step: float = 0.25) -> np.ndarray:
    """Points off every cell boundary (offset by step/2), 2 units beyond the free region."""
    (x0, y0, x1, y1), _ = _FREE[name]
    xs = np.arange(x0 - 2, x1 + 2, step) + step / 2
    ys = np.arange(y0 - 2, y1 + 2, step) + step / 2
    return np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)


def _wrap(a):
    return jnp.where(a > math.pi, a - 2 * math.pi, jnp.where(a < -math.pi, a + 2 * math.pi, a))


def _waypoint_action(obs, idx, wps):
    """obs [10], idx [] int, wps [K, 2] → (action [2], idx). Turn toward the waypoint, drive
    when aligned, switch to the next waypoint within 0.5."""
    xy, th = obs[:2], obs[2]
    close = jnp.linalg.norm(wps[idx] - xy) < 0.5
    idx = jnp.minimum(idx + close.astype(jnp.int32), wps.shape[0] - 1)
    d = wps[idx] - xy
    dist = jnp.linalg.norm(d)
    err = _wrap(jnp.arctan2(d[1], d[0]) - th)
    a1 = jnp.clip(err, -0.25, 0.25)
    a0 = jnp.where(jnp.abs(err - a1) < 0.2, jnp.minimum(dist, 1.0), 0.0)
    return jnp.stack([a0, a1]), idx


class _Rollouts:
    """Per maze: the env, and `run(key, goals [E,2], actions [T,E,2], scripted [E])`
    → (final State, ag [T,E,2], success [T,E], obs [T,E,10])."""

    def __init__(self):
        self.envs, self.fns, self.cache = {}, {}, {}

    def env(self, name):
        if name not in self.envs:
            self.envs[name] = envs_mjx.make(name)
        return self.envs[name]

    def wps(self, name):
        w = list(_WAYPOINTS[name])
        w += [w[-1]] * (_K - len(w))
        return jnp.broadcast_to(jnp.asarray(w, jnp.float32)[None], (E, _K, 2))

    def fn(self, name, env=None):
        key = name if env is None else (name, id(env))
        if key in self.fns:
            return self.fns[key]
        env = env or self.env(name)

        @jax.jit
        def run(rng, goals, actions, scripted, wps, keys=None):
            # keys [E]: per-env reset keys (default: split(rng, E)), so a test can permute them
            keys = jax.random.split(rng, goals.shape[0]) if keys is None else keys
            state = jax.vmap(env.reset_with_goal)(keys, goals)
            idx = jnp.zeros(goals.shape[0], jnp.int32)

            def body(carry, a_open):
                state, idx = carry
                a_wp, idx = jax.vmap(_waypoint_action)(state.obs, idx, wps)
                a = jnp.where(scripted[:, None], a_wp, a_open)
                state = jax.vmap(env.step)(state, a)
                return (state, idx), (state.info["achieved_goal"], state.info["success"], state.obs)

            (state, _), (ag, succ, obs) = jax.lax.scan(body, (state, idx), actions)
            return state, ag, succ, obs

        self.fns[key] = run
        return run

    def aggressive_actions(self, name, seed=1):
        """Full speed forward with a random-walk heading: hits walls constantly."""
        env = self.env(name)
        k1, k2, k3 = jax.random.split(jax.random.key(seed), 3)
        t = env.horizon
        turn = jax.random.uniform(k1, (t, E), minval=-0.25, maxval=0.25)
        turn = jnp.where(jax.random.uniform(k2, (t, E)) < 0.7, 0.0, turn)  # long straight runs
        a0 = jnp.where(jax.random.uniform(k3, (1, E)) < 0.8, 1.0, -1.0) * jnp.ones((t, 1))
        return jnp.stack([a0, turn], -1)

    def main(self, name):
        """Rows 0..E/2−1 scripted to the final goal, the rest aggressive. Cached."""
        if name not in self.cache:
            env = self.env(name)
            goals = jnp.broadcast_to(env.final_goal, (E, 2))
            scripted = jnp.arange(E) < E // 2
            acts = self.aggressive_actions(name)
            args = (jax.random.key(0), goals, acts, scripted, self.wps(name))
            out = self.fn(name)(*args)
            self.cache[name] = (args, jax.device_get(out))
        return self.cache[name]


@pytest.fixture(scope="module")
def ro():
    return _Rollouts()


# ---- layout ---------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_is_free_matches_spec(name, ro):
    pts = _grid(name)
    got = np.asarray(ro.env(name).is_free(jnp.asarray(pts)))
    np.testing.assert_array_equal(got, spec_free(name, pts))


@pytest.mark.parametrize("name", NAMES)
def test_seams_between_wall_cells_are_walls(name, ro):
    """The shared edge of two adjacent wall cells lies inside the wall (the grid test above
    samples off cell boundaries, so it cannot see this)."""
    cells = [tuple(c) for c in ro.env(name).layout.wall_cells]
    pts = []
    for x0, y0, x1, y1 in cells:
        for a in cells:
            if a == (x1, y0, x1 + (x1 - x0), y1):  # right neighbour is a wall too
                pts.append((x1, (y0 + y1) / 2))
            if a == (x0, y1, x1, y1 + (y1 - y0)):  # upper neighbour is a wall too
                pts.append(((x0 + x1) / 2, y1))
    assert pts
    got = np.asarray(ro.env(name).is_free(jnp.asarray(pts, jnp.float32)))
    assert not got.any(), np.asarray(pts)[got]


@pytest.mark.parametrize("name", NAMES)
def test_is_free_margin(name, ro):
    pts = _grid(name)
    got = np.asarray(ro.env(name).is_free(jnp.asarray(pts), margin=0.5))
    # With a max-norm margin, free ⇔ the 0.5-square around the point is free (corners suffice
    # on a 0.25 grid offset by 0.125 as long as we also test the centre and edge midpoints).
    offs = np.array([(dx, dy) for dx in (-0.5, 0, 0.5) for dy in (-0.5, 0, 0.5)])
    want = np.all(spec_free(name, pts[:, None] + offs[None]), axis=1)
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("name", NAMES)
def test_layout_start_and_goal(name, ro):
    env = ro.env(name)
    lay = MazeLayout.parse(MAZES[name].layout)
    assert lay.cell_centre(*lay.start_cell) == (0.0, 0.0)
    assert bool(env.is_free(jnp.zeros(2), margin=1.5))
    assert bool(env.is_free(env.final_goal, margin=1.5))
    np.testing.assert_array_equal(env.goal_low, np.asarray(_FREE[name][0][:2], np.float32))
    np.testing.assert_array_equal(env.goal_high, np.asarray(_FREE[name][0][2:], np.float32))


@pytest.mark.parametrize("name", NAMES)
def test_probe_corridor_follows_the_waypoints(name):
    """The curriculum probe's corridor (a breadth-first cell path) turns exactly at the
    hand-written waypoints, and path positions equal arc lengths summed by hand."""
    from experiments.probe_curriculum import corridor, path_position

    facts = MAZES[name]
    line = corridor(MazeLayout.parse(facts.layout), np.asarray(facts.final_goal, np.float64))
    d = np.diff(line, axis=0)
    turn = np.abs(d[1:, 0] * d[:-1, 1] - d[1:, 1] * d[:-1, 0]) > 0  # cross product ≠ 0
    corners = [tuple(p) for p in line[1:-1][turn]] + [tuple(line[-1])]
    assert corners == [tuple(map(float, w)) for w in _WAYPOINTS[name]]
    wps = np.asarray([(0, 0)] + _WAYPOINTS[name], np.float64)
    arc = np.concatenate([[0.0], np.cumsum(np.abs(np.diff(wps, axis=0)).sum(axis=1))])
    mid = (wps[:-1] + wps[1:]) / 2
    # a point 0.7 off each leg's midpoint, sideways: it projects onto the midpoint
    side = np.stack([-np.sign(np.diff(wps, axis=0)[:, 1]), np.sign(np.diff(wps, axis=0)[:, 0])], 1)
    got = path_position(line, np.concatenate([wps, mid + 0.7 * side]))
    np.testing.assert_allclose(got, np.concatenate([arc, (arc[:-1] + arc[1:]) / 2]), atol=1e-12)


def _geom_blocked(model: mujoco.MjModel, pts: np.ndarray) -> np.ndarray:
    """pts [P, 2] → bool [P]: inside some wall geom (plane half-space or box) of the model."""
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    blocked = np.zeros(len(pts), bool)
    for g in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g)
        if not name.startswith("wall"):
            continue
        pos, mat = data.geom_xpos[g], data.geom_xmat[g].reshape(3, 3)
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
            n = mat[:, 2]
            assert abs(n[2]) < 1e-9, "wall planes must be vertical"
            blocked |= (pts - pos[:2]) @ n[:2] < 0
        else:
            assert model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
            np.testing.assert_allclose(mat, np.eye(3), atol=1e-9)
            size = model.geom_size[g]
            # The box must span the sphere's height (z ∈ [0, 1]).
            assert pos[2] - size[2] <= 0 and pos[2] + size[2] >= 1
            blocked |= np.all(np.abs(pts - pos[:2]) < size[:2], axis=1)
    return blocked


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("walls", ["merged", "cells"])
def test_mjx_wall_geoms_cover_exactly_the_walls(name, walls, ro):
    env = ro.env(name) if walls == "merged" else envs_mjx.make(name, walls=walls)
    model = env.mj_model
    pts = _grid(name)
    np.testing.assert_array_equal(_geom_blocked(model, pts), ~spec_free(name, pts))
    n_wall = sum(
        mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g).startswith("wall")
        for g in range(model.ngeom)
    )
    if walls == "merged":
        assert n_wall == 4 + {"PointUMaze": 1, "PointNMaze": 2, "PointSpiralMaze": 3}[name]


@pytest.mark.parametrize("name", NAMES)
def test_contact_filtering(name, ro):
    """Only the sphere collides, and only with floor and walls (the arrow never does)."""
    m = ro.env(name).mj_model
    gname = lambda g: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
    pairs = set()
    for a in range(m.ngeom):
        for b in range(a + 1, m.ngeom):
            if m.geom_bodyid[a] == m.geom_bodyid[b]:
                continue
            if (m.geom_contype[a] & m.geom_conaffinity[b]) or (
                m.geom_contype[b] & m.geom_conaffinity[a]
            ):
                pairs.add(frozenset((gname(a), gname(b))))
    others = {gname(g) for g in range(m.ngeom)} - {"pointbody", "pointarrow"}
    assert pairs == {frozenset(("pointbody", o)) for o in others}


def test_layout_parse_rejects_bad_input():
    with pytest.raises(ValueError, match="unknown cell"):
        MazeLayout.parse("BBB / BXB / BBB")
    with pytest.raises(ValueError, match="start"):
        MazeLayout.parse("BBB / BEB / BBB")
    with pytest.raises(ValueError, match="outer ring"):
        MazeLayout.parse("BBB / BRE / BBB").mjx_walls()
    assert LAYOUTS["U"] == "BBBBB / BREEB / BBBEB / BEEEB / BBBBB"


# ---- manual wall check against a float64 loop of the reference semantics --------------------
def _ref_wall_check(lines, old, new, restitution=0.8):
    """Undirected segment-vs-segment test, nearest crossing, reflect, revert if still crossing."""

    def crossings(a, b):
        out = []
        for c, d in lines:
            r, s = b - a, d - c
            den = r[0] * s[1] - r[1] * s[0]
            if abs(den) < 1e-12:
                continue
            q = c - a
            t = (q[0] * s[1] - q[1] * s[0]) / den
            u = (q[0] * r[1] - q[1] * r[0]) / den
            if 0 <= t <= 1 and 0 <= u <= 1:
                out.append((t, c, d))
        return out

    hits = crossings(old, new)
    if not hits:
        return new
    t, c, d = min(hits, key=lambda h: h[0])
    p = old + t * (new - old)
    tang = (d - c) / np.linalg.norm(d - c)
    foot = c + np.dot(new - c, tang) * tang
    refl = 2 * foot - new
    pos = p + restitution * (refl - p)
    return old if crossings(old, pos) else pos


@pytest.mark.parametrize("name", NAMES)
def test_wall_check_matches_reference_loop(name, ro):
    env = ro.env(name)
    wl = env.layout.wall_lines(0.4)
    lines = [
        (c - wl.half_length * t, c + wl.half_length * t)
        for c, t in zip(wl.centre.astype(np.float64), wl.tangent.astype(np.float64), strict=True)
    ]
    rng = np.random.default_rng(0)
    (x0, y0, x1, y1), _ = _FREE[name]
    cand = rng.uniform((x0, y0), (x1, y1), size=(4000, 2))
    old = cand[np.asarray(env.is_free(jnp.asarray(cand), margin=0.45))][:600]
    new = old + rng.uniform(-1.5, 1.5, size=old.shape)
    got = np.asarray(jax.jit(jax.vmap(env._wall_check))(jnp.asarray(old), jnp.asarray(new)))
    want = np.stack([_ref_wall_check(lines, o, n) for o, n in zip(old, new, strict=True)])
    moved = np.any(np.abs(want - new) > 1e-6, axis=1)
    assert moved.sum() > 50  # the sample really exercises the walls
    np.testing.assert_allclose(got, want, atol=1e-4)
    assert np.all(np.asarray(env.is_free(jnp.asarray(got), margin=0.399)))


def test_wall_check_closed_form(ro):
    env = ro.env("PointUMaze")
    check = jax.jit(env._wall_check)
    # East outer line at x = 10 − 0.4: crossing at 9.6, reflected 0.8 of the way back.
    got = check(jnp.array([8.0, 0.0]), jnp.array([10.0, 0.0]))
    np.testing.assert_allclose(got, [9.6 - 0.8 * 0.4, 0.0], atol=1e-5)
    # Into the NE corner: the bounce off x = 9.6 crosses y = 9.6 → stay at the old position.
    got = check(jnp.array([9.5, 9.0]), jnp.array([9.9, 9.9]))
    np.testing.assert_array_equal(got, [9.5, 9.0])
    # A free move is untouched.
    got = check(jnp.array([0.0, 0.0]), jnp.array([1.0, 0.5]))
    np.testing.assert_array_equal(got, [1.0, 0.5])


# ---- rollouts ------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_scripted_policy_reaches_final_goal(name, ro):
    env = ro.env(name)
    _, (_, ag, succ, _) = ro.main(name)
    succ = succ[:, : E // 2]
    assert succ.any(axis=0).all(), f"{(~succ.any(axis=0)).sum()} scripted episodes failed"
    first = succ.argmax(axis=0)
    assert first.max() < env.horizon
    d = np.linalg.norm(ag[first, np.arange(E // 2)] - np.asarray(env.final_goal), axis=-1)
    assert np.all(d <= env.success_radius)


@pytest.mark.parametrize("name", NAMES)
def test_driving_into_walls_never_crosses_them(name, ro):
    env = ro.env(name)
    _, (_, ag, _, obs) = ro.main(name)
    assert np.all(np.isfinite(obs))
    assert np.all(np.asarray(env.is_free(jnp.asarray(ag), margin=0.35)))
    # Not vacuous: the aggressive half spends many steps pressed against walls.
    agg = ag[:, E // 2 :]
    near = ~np.asarray(env.is_free(jnp.asarray(agg), margin=0.6))
    assert near.mean() > 0.1
    # As in the reference, the physics step runs at the kinematic target, before the manual
    # check pulls the point back, so a move into a wall meets a deep contact and leaves a large
    # velocity in the observation (clipped to ±10 only before the next step). Guard: no blow-up.
    assert np.abs(obs[..., 3:6]).max() < 200.0


# One maze in the default suite: the batch code is the same for every layout (the Spiral has
# the most walls); the other two run with the slow checks.
@pytest.mark.parametrize("name", [pytest.param(n, marks=() if n == "PointSpiralMaze"
                                               else pytest.mark.slow) for n in NAMES])
def test_env_in_batch_equals_env_alone(name, ro):
    """Env i of the batch of E = 256 against env i stepped alone (no vmap, one env at a time)
    and against env i at another row of a shuffled batch: no env's state leaks into another's.

    Stepped alone, XLA compiles other code than for the batch, so contact solves round
    differently in the last bit, and a wall reflection turns a 1-ulp difference into another
    path: the scripted rows (corridor centre lines) keep bit-identical positions and success
    over the whole episode (their small contact velocities differ by ≈ 1e-11), the wall-bound
    ones agree until their first contacts (measured: first difference of 1 ulp at step 6).
    A shuffled batch runs the same program: there every row must be bit-identical after the
    shuffle is undone."""
    args, (_, ag, succ, obs) = ro.main(name)
    key, goals, acts, scripted, wps = args
    env = ro.env(name)
    idx = np.array([0, E // 2 - 1, E // 2, E - 1])  # two scripted, two open-loop rows

    def one(xs):
        k, g, a, s, w = xs
        state = env.reset_with_goal(k, g)

        def body(carry, a_open):
            st, i = carry
            a_wp, i = _waypoint_action(st.obs, i, w)
            st = env.step(st, jnp.where(s, a_wp, a_open))
            return (st, i), (st.info["achieved_goal"], st.info["success"], st.obs)

        return jax.lax.scan(body, (state, jnp.zeros((), jnp.int32)), a)[1]

    alone = jax.jit(lambda *xs: jax.lax.map(one, xs))  # lax.map: the unbatched program per env
    keys = jax.random.split(key, E)
    ag1, succ1, obs1 = jax.device_get(alone(keys[idx], goals[idx],
                                            jnp.swapaxes(acts[:, idx], 0, 1), scripted[idx],
                                            wps[idx]))
    ag_b, obs_b = np.swapaxes(ag[:, idx], 0, 1), np.swapaxes(obs[:, idx], 0, 1)
    np.testing.assert_array_equal(ag1[:2], ag_b[:2])
    np.testing.assert_allclose(obs1[:2], obs_b[:2], rtol=0, atol=1e-6)  # contact velocities
    np.testing.assert_array_equal(succ1[:2], np.swapaxes(succ[:, idx[:2]], 0, 1))
    np.testing.assert_allclose(ag1[2:, :5], ag_b[2:, :5], rtol=0, atol=1e-5)
    assert np.any(succ1[:2] > 0) and not np.array_equal(obs1[0], obs1[-1])  # rows really differ

    # The same program on a shuffled batch: row i now sits at row perm⁻¹(i) among other envs.
    perm = np.random.default_rng(0).permutation(E)
    run = ro.fn(name)
    out = jax.device_get(run(key, goals[perm], acts[:, perm], scripted[perm], wps[perm],
                             keys=keys[perm]))
    inv = np.argsort(perm)
    np.testing.assert_array_equal(out[1][:, inv], ag)
    np.testing.assert_array_equal(out[3][:, inv], obs)
    np.testing.assert_array_equal(out[2][:, inv], succ)


@pytest.mark.parametrize("name", NAMES)
def test_shapes_under_vmap_and_jit(name, ro):
    env = ro.env(name)
    _, (state, ag, succ, obs) = ro.main(name)
    t = env.horizon
    assert env.observation_size == 10 and env.action_size == 2 and env.goal_size == 2
    assert obs.shape == (t, E, 10) and ag.shape == (t, E, 2) and succ.shape == (t, E)
    assert state.obs.shape == (E, 10) and state.reward.shape == (E,) and state.done.shape == (E,)
    assert state.info["t"].shape == (E,) and np.all(state.info["t"] == t)
    assert np.all(state.done == 1.0)
    np.testing.assert_array_equal(state.reward, state.info["success"] - 1.0)
    np.testing.assert_array_equal(obs[..., 6:8], ag)  # policy obs = [raw, ag, goal]
    np.testing.assert_array_equal(obs[..., :2], ag)
    np.testing.assert_array_equal(obs[..., 8:], np.broadcast_to(env.final_goal, (t, E, 2)))
    # Unbatched step: shapes by tracing only; a batched action without vmap is rejected.
    s0 = jax.eval_shape(env.reset, jax.random.key(0))
    s1 = jax.eval_shape(env.step, s0, jax.ShapeDtypeStruct((2,), jnp.float32))
    assert s1.obs.shape == (10,) and s1.reward.shape == ()
    assert s1.info["achieved_goal"].shape == (2,)
    with pytest.raises(ValueError, match="vmap"):
        jax.eval_shape(env.step, s0, jax.ShapeDtypeStruct((4, 2), jnp.float32))


@pytest.mark.parametrize("name", NAMES)
def test_reset_distribution(name, ro):
    env = ro.env(name)
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(3), 512))
    q, v = np.asarray(s.pipeline_state.qpos), np.asarray(s.pipeline_state.qvel)
    assert np.all(np.abs(q) <= 0.1) and np.abs(q).max() > 0.09
    assert abs(v.std() - 0.1) < 0.01 and abs(v.mean()) < 0.01
    np.testing.assert_array_equal(s.obs[:, :6], np.concatenate([q, v], 1))
    np.testing.assert_array_equal(s.info["t"], 0)


def test_nan_action_replaced_and_counted(ro):
    name = "PointUMaze"
    env = ro.env(name)
    args, _ = ro.main(name)
    key, goals, actions, scripted, wps = args
    scripted = jnp.zeros(E, bool)
    bad = (jnp.arange(env.horizon)[:, None] % 10 == 3) & (jnp.arange(E)[None] < 8)  # [T, E]
    a_nan = actions.at[..., 0].set(jnp.where(bad, jnp.nan, actions[..., 0]))
    a_zero = actions.at[..., 0].set(jnp.where(bad, 0.0, actions[..., 0]))
    run = ro.fn(name)
    s_nan, ag_nan, _, obs_nan = jax.device_get(run(key, goals, a_nan, scripted, wps))
    s_zero, ag_zero, _, _ = jax.device_get(run(key, goals, a_zero, scripted, wps))
    assert np.all(np.isfinite(obs_nan))
    np.testing.assert_array_equal(ag_nan, ag_zero)  # NaN entries act as 0
    np.testing.assert_array_equal(s_nan.metrics["nan_actions"], np.asarray(bad.sum(0), np.float32))
    np.testing.assert_array_equal(s_zero.metrics["nan_actions"], 0.0)


def test_actions_are_clipped_to_the_policy_range(ro):
    """The reference applies the policy's output (clamped to [−1, 1]) unclipped: the turn
    reaches ±1 rad, beyond the ±0.25 action box that only shapes random warm-up actions."""
    name = "PointUMaze"
    env = ro.env(name)
    args, _ = ro.main(name)
    key, goals, actions, _, wps = args
    scripted = jnp.zeros(E, bool)
    run = ro.fn(name)
    big = 5.0 * actions
    clipped = jnp.clip(big, -1.0, 1.0)
    in_box = jnp.clip(big, env.action_low[None, None], env.action_high[None, None])
    _, ag1, _, _ = jax.device_get(run(key, goals, big, scripted, wps))
    _, ag2, _, _ = jax.device_get(run(key, goals, clipped, scripted, wps))
    _, ag3, _, _ = jax.device_get(run(key, goals, in_box, scripted, wps))
    np.testing.assert_array_equal(ag1, ag2)
    assert np.max(np.abs(ag1 - ag3)) > 0.5  # turns past ±0.25 take effect
    assert env.spec.clip_low == (-1.0, -1.0) and env.spec.clip_high == (1.0, 1.0)


@pytest.mark.slow
def test_turn_clip_closed_form():
    """One step from rest: θ₁ = θ₀ + 1 for a1 = 1 (closed form), θ₀ + 0.25 with turn_clip 0.25."""
    name = "PointUMaze"
    env = envs_mjx.make(name)
    s0 = env.reset_with_goal(jax.random.PRNGKey(0), env.final_goal)
    s1 = env.step(s0, jnp.array([0.0, 1.0]))
    theta0 = float(s0.pipeline_state.qpos[2])
    assert float(s1.pipeline_state.qpos[2]) == pytest.approx(theta0 + 1.0, abs=0.05)
    narrow = envs_mjx.make(name, turn_clip=0.25)
    t1 = narrow.step(narrow.reset_with_goal(jax.random.PRNGKey(0), env.final_goal),
                     jnp.array([0.0, 1.0]))
    assert float(t1.pipeline_state.qpos[2]) == pytest.approx(theta0 + 0.25, abs=0.05)


@pytest.mark.parametrize("name", NAMES)
def test_first_step_kinematics(name, ro):
    """Step 1 (no wall within reach of the start) against the closed form of the kinematic step
    followed by one semi-implicit Euler step: q1 = q_kin + dt·v1, v1 the velocity after it."""
    env = ro.env(name)
    args, (_, ag, _, obs) = ro.main(name)
    key, goals, actions, _, _ = args
    s0 = jax.device_get(jax.vmap(env.reset_with_goal)(jax.random.split(key, E), goals))
    q0 = np.asarray(s0.pipeline_state.qpos, np.float64)
    a = np.asarray(actions[0], np.float64)
    rows = slice(E // 2, E)  # open-loop rows: the actions above are the ones applied
    th = q0[:, 2] + a[:, 1]
    th = np.where(th > np.pi, th - 2 * np.pi, np.where(th < -np.pi, th + 2 * np.pi, th))
    v1 = np.asarray(obs[0, :, 3:6], np.float64)
    xy = q0[:, :2] + np.stack([np.cos(th), np.sin(th)], -1) * a[:, :1] + env.dt * v1[:, :2]
    np.testing.assert_allclose(ag[0, rows], xy[rows], atol=1e-5)
    np.testing.assert_allclose(obs[0, rows, 2], (th + env.dt * v1[:, 2])[rows], atol=1e-5)


# ---- goal handling -------------------------------------------------------------------------
def test_success_exactly_at_radius(ro):
    env = ro.env("PointUMaze")
    ag = jnp.array([[1.0, 2.0], [1.0, 2.0], [1.0, 2.0], [-3.0, 4.0]])
    g = jnp.array([[1.5, 2.0], [1.0, 1.5], [1.0, np.nextafter(np.float32(2.5), np.float32(3))],
                   [-3.0, 4.0]])
    np.testing.assert_array_equal(env.is_success(ag, g), [True, True, False, True])
    assert env.success_radius == 0.5


@pytest.mark.parametrize("name", NAMES)
def test_with_goal_changes_only_goal_and_success(name, ro):
    env = ro.env(name)
    _, (state, _, _, _) = ro.main(name)
    ag = state.info["achieved_goal"]
    new_goals = np.where(np.arange(E)[:, None] % 2 == 0, ag, ag + np.float32(3.0))
    s2 = jax.device_get(jax.vmap(env.with_goal)(state, jnp.asarray(new_goals)))
    np.testing.assert_array_equal(s2.obs[:, :8], state.obs[:, :8])
    np.testing.assert_array_equal(s2.obs[:, 8:], new_goals)
    np.testing.assert_array_equal(s2.info["goal"], new_goals)
    np.testing.assert_array_equal(s2.info["success"], (np.arange(E) % 2 == 0).astype(np.float32))
    for k in ("achieved_goal", "t"):
        np.testing.assert_array_equal(s2.info[k], state.info[k])
    np.testing.assert_array_equal(s2.reward, state.reward)
    np.testing.assert_array_equal(s2.done, state.done)
    jax.tree.map(np.testing.assert_array_equal, s2.pipeline_state, state.pipeline_state)


def test_auto_reset_only_done_envs(ro):
    name = "PointNMaze"
    env = ro.env(name)
    _, (state, _, _, _) = ro.main(name)
    done = (np.arange(E) % 3 == 0).astype(np.float32)
    state = state.replace(done=jnp.asarray(done))
    goals = jnp.asarray(np.random.default_rng(0).uniform(-2, 10, (E, 2)), jnp.float32)
    out = jax.device_get(
        jax.jit(lambda s, k, g: envs_mjx.auto_reset(env, s, k, g))(state, jax.random.key(9), goals)
    )
    d = done > 0
    np.testing.assert_array_equal(out.info["goal"][d], np.asarray(goals)[d])
    np.testing.assert_array_equal(out.info["t"][d], 0)
    np.testing.assert_array_equal(out.obs[d, 8:], np.asarray(goals)[d])
    assert np.all(np.abs(out.pipeline_state.qpos[d]) <= 0.1)
    np.testing.assert_array_equal(out.done[d], 0.0)
    keep = lambda a, b: np.testing.assert_array_equal(np.asarray(a)[~d], np.asarray(b)[~d])
    jax.tree.map(keep, out.pipeline_state, state.pipeline_state)
    keep(out.obs, state.obs)
    keep(out.info["goal"], state.info["goal"])
    keep(out.info["t"], state.info["t"])
    with pytest.raises(ValueError, match="goals shape"):
        envs_mjx.auto_reset(env, state, jax.random.key(0), goals[:3])


# ---- registry ------------------------------------------------------------------------------
def test_registry_and_overrides():
    assert set(NAMES) <= set(envs_mjx.names())
    with pytest.raises(ValueError, match="PointUMaze") as e:
        envs_mjx.make("PointUMazee")
    assert all(n in str(e.value) for n in NAMES)
    with pytest.raises(ValueError, match="bogus"):
        envs_mjx.make("PointUMaze", bogus=1)
    with pytest.raises(ValueError, match="integrator"):
        envs_mjx.make("PointUMaze", integrator="rk5")
    with pytest.raises(ValueError, match="'PGS'"):
        envs_mjx.make("PointUMaze", solver="PGS")
    for name in ("PointUMaze", "AntUMaze", "SawyerPegPush"):  # one shared check
        with pytest.raises(ValueError, match="ls_iterations=0"):
            envs_mjx.make(name, ls_iterations=0)
    env = envs_mjx.make("PointSpiralMaze", horizon=7)
    assert env.horizon == 7 and env.spec.final_goal == (8.0, -8.0)
    for name, t, g in [("PointUMaze", 100, (0, 8)), ("PointNMaze", 100, (8, 16)),
                       ("PointSpiralMaze", 200, (8, -8))]:
        spec = envs_mjx.make(name).spec
        assert spec.horizon == t and spec.final_goal == g and spec.success_radius == 0.5
        assert spec.action_low == (-1.0, -0.25) and spec.action_high == (1.0, 0.25)
    m = envs_mjx.make("PointUMaze", **REFERENCE_PHYSICS).mj_model
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4 and m.opt.timestep == 0.02
    # KEY=VALUE options (the trainer's --env-options), literals where they parse
    opts = envs_mjx.base.parse_options(["horizon=7", "integrator=rk4", "timestep=0.02"])
    assert opts == {"horizon": 7, "integrator": "rk4", "timestep": 0.02}
    with pytest.raises(ValueError, match="'horizon'"):
        envs_mjx.base.parse_options(["horizon"])


# ---- physics choice: fast (Euler, merged walls) vs reference physics -------------------------
@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_euler_matches_reference_physics_outcomes(name, ro):
    """The decision test for the fast physics: the same scripted episodes under the default
    physics and under REFERENCE_PHYSICS (RK4, a box per wall cell, arrow collisions, default
    solver) succeed alike, with first-success steps within 0.25 steps on average."""
    env_fast = ro.env(name)
    env_ref = envs_mjx.make(name, **REFERENCE_PHYSICS)
    args, _ = ro.main(name)
    key, goals, actions, _, wps = args
    n = 32
    out = {}
    for tag, env in (("fast", env_fast), ("ref", env_ref)):
        run = ro.fn(name, env)
        out[tag] = jax.device_get(
            run(key, goals[:n], actions[:, :n], jnp.ones(n, bool), wps[:n])
        )
    s_fast, s_ref = out["fast"][2], out["ref"][2]
    gap = np.abs(s_fast.argmax(0).astype(float) - s_ref.argmax(0))
    vel = {k: float(np.abs(v[3][..., 3:6]).mean()) for k, v in out.items()}
    print(
        f"\n{name}: success fast {s_fast.any(0).mean():.3f} ref {s_ref.any(0).mean():.3f}; "
        f"first-success step fast {s_fast.argmax(0).mean():.2f} ref {s_ref.argmax(0).mean():.2f}, "
        f"mean |gap| {gap.mean():.3f}; mean |velocity| {vel}"
    )
    assert s_fast.any(0).all() and s_ref.any(0).all()
    assert gap.mean() <= 0.25, gap
    # Wall-pushing open-loop episodes: states diverge (contact velocities differ), but both
    # physics keep the point out of the walls; the figures are printed for the record.
    agg = {}
    for tag, env in (("fast", env_fast), ("ref", env_ref)):
        agg[tag] = jax.device_get(
            ro.fn(name, env)(key, goals[:n], actions[:, :n], jnp.zeros(n, bool), wps[:n])
        )
        assert np.all(np.asarray(env.is_free(jnp.asarray(agg[tag][1]), margin=0.35)))
    d = np.linalg.norm(agg["fast"][1] - agg["ref"][1], axis=-1)
    vel = {k: float(np.abs(v[3][..., 3:6]).mean()) for k, v in agg.items()}
    vmax = {k: float(np.abs(v[3][..., 3:6]).max()) for k, v in agg.items()}
    print(
        f"{name} wall-pushing: |Δxy| after 10 steps {d[9].mean():.3f}, at the end "
        f"{d[-1].mean():.3f}; mean |velocity| {vel}; max |velocity| {vmax}"
    )
    # Wall behaviour stays that of the reference up to contact noise (measured with the default
    # 2 / 4 solver iterations: ratio ≤ 2.3, |Δxy| ≤ 0.09): the guard on cutting iterations.
    assert vel["fast"] <= 3.0 * vel["ref"], vel
    assert d[9].mean() <= 0.15, d[9].mean()


def test_probe_goal_history_by_window():
    """The probe's per-window history of the curriculum goals' path positions: rounds with
    goals at hand-written U-maze waypoints, arc lengths summed by hand."""
    from experiments.probe_curriculum import corridor, goal_history

    facts = MAZES["PointUMaze"]
    line = corridor(MazeLayout.parse(facts.layout), np.asarray(facts.final_goal, np.float64))
    wps = np.asarray([(0, 0)] + _WAYPOINTS["PointUMaze"], np.float64)
    arc = np.concatenate([[0.0], np.cumsum(np.abs(np.diff(wps, axis=0)).sum(axis=1))])
    at = lambda *i: wps[list(i)].tolist()  # noqa: E731
    records = [
        {"env_steps": 100, "goals": at(1, 1, 1)},
        {"env_steps": 200, "goals": at(0, 2, 2), "eval/success_rate": 0.3},
        {"env_steps": 300, "goals": at(0, 0, 1)},
        {"env_steps": 1000, "goals": at(0, 3, 3), "curriculum/goal_p": 0.2,
         "curriculum/candidate_p_max": 0.9, "curriculum/pool_to_final_min": 3.0,
         "curriculum/goal_v_anchored": 10.0},
        {"env_steps": 1100, "curriculum/goal_p": 0.4, "curriculum/candidate_p_max": 0.5,
         "curriculum/pool_to_final_min": 1.0, "curriculum/goal_v_anchored": 20.0},
        # the second record opens the next window of 1,000 steps; neither logs goal_v
        {"env_steps": 1500, "eval/success_rate": 1.0},
        {"env_steps": 1600, "eval/success_rate": 0.5},
    ]
    rows = goal_history(line, records, 1000)
    assert [(r["from"], r["to"], r["rounds"]) for r in rows] == [(0, 1000, 3), (1000, 2000, 1)]
    # round medians: arc[1], arc[2], arc[0] in the first window; arc[3] in the second
    assert rows[0]["median"] == pytest.approx(arc[1]) and rows[0]["max"] == pytest.approx(arc[2])
    assert rows[0]["farthest"] == pytest.approx(arc[2]) and rows[0]["eval"] == 0.3
    assert rows[1]["median"] == rows[1]["max"] == rows[1]["farthest"] == pytest.approx(arc[3])
    assert rows[1]["eval"] == 1.0
    # the proposals' diagnostics: medians over the window's proposals, nan where none logged
    assert np.isnan(rows[0]["goal_p"]) and np.isnan(rows[0]["pool_to_final_min"])
    assert rows[1]["goal_p"] == pytest.approx(0.3)
    assert rows[1]["candidate_p_max"] == pytest.approx(0.7)
    assert rows[1]["pool_to_final_min"] == pytest.approx(2.0)
    assert rows[1]["goal_v_anchored"] == pytest.approx(15.0) and np.isnan(rows[1]["goal_v"])
    # best candidates at 0.9 and 0.5: one of the two proposals ties; none logged in window 0
    assert rows[1]["tied"] == 0.5 and np.isnan(rows[0]["tied"])


def test_probe_history_from_the_log_alone(tmp_path, capsys):
    """`--history` reads a member's config.json and metrics.jsonl only: a sweep directory with
    no checkpoint prints the window's row (U-maze waypoints, arc lengths summed by hand)."""
    import dataclasses
    import json

    from experiments.probe_curriculum import print_history
    from outpace_jax.config import TrainConfig

    wps = np.asarray([(0, 0)] + _WAYPOINTS["PointUMaze"], np.float64)
    arc = np.concatenate([[0.0], np.cumsum(np.abs(np.diff(wps, axis=0)).sum(axis=1))])
    member = tmp_path / "000_default_s0"
    member.mkdir()
    config = dataclasses.asdict(TrainConfig(env="PointUMaze"))
    (member / "config.json").write_text(json.dumps(config))
    recs = [{"env_steps": 100, "goals": wps[[2, 2]].tolist()},
            {"env_steps": 200, "goals": wps[[3, 3]].tolist(), "eval/success_rate": 0.5}]
    # best candidates' p: the first window's is left out of the tie count; 0.515 ties, 0.47 not
    recs += [{"env_steps": s, "curriculum/candidate_p_max": p, "curriculum/goal_p": p / 2}
             for s, p in ((300, 0.5), (1200, 0.515), (1300, 0.47))]
    (member / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    print_history(str(tmp_path), 0, 1000)
    out = capsys.readouterr().out
    assert ("proposals from 1,000 env steps on: 2; best candidate's p within 0.02 of 0.5 in 1 "
            "(0.50); median goal_p 0.246\n") in out  # (0.2575 + 0.235) / 2
    median = np.median([arc[2], arc[3]])
    assert f"| 0–1,000 | 2 | {median:.1f} | {arc[3]:.1f} | {arc[3]:.1f} | 0.5 |" in out
    assert "largest fall-back" in out and ": nan at nan env steps" in out  # 2 rounds < 5
    # the waypoints lie on the corridor's centre line, 2 from the box's edges
    assert "of the 4 goals, within 1.5 of each corner" in out and out.count(" 0%") == 4
    print_history(str(tmp_path), 0, 1000, until=100)  # the first round only
    out = capsys.readouterr().out
    assert f"| 0–1,000 | 1 | {arc[2]:.1f} | {arc[2]:.1f} | {arc[2]:.1f} | nan |" in out
    with pytest.raises(SystemExit, match="holds 1 member logs"):
        print_history(str(tmp_path), 1, 1000)


def test_probe_history_from_a_report_folder(tmp_path, capsys):
    """A folder that `experiments.report` wrote holds each member's curriculum history: the
    probe prints from it what it prints from the sweep's own logs, and the history keeps the
    goals, evaluations and proposal diagnostics only (goals rounded to 3 decimals)."""
    import dataclasses
    import gzip
    import json

    from experiments import report
    from experiments.probe_curriculum import print_history
    from outpace_jax.config import TrainConfig

    wps = np.asarray([(0, 0)] + _WAYPOINTS["PointUMaze"], np.float64)
    sweep = tmp_path / "sweep"
    config = json.dumps(dataclasses.asdict(TrainConfig(env="PointUMaze")))
    for m, order in (("000_default_s0", [1, 2, 3, 2, 3, 3]),
                     ("001_default_s1", [1, 1, 2, 3, 3, 2])):
        (sweep / m).mkdir(parents=True)
        (sweep / m / "config.json").write_text(config)
        recs = []
        for i, w in enumerate(order):
            step = 1000 * (i + 1)
            recs.append({"env_steps": step, "wall_s": float(i), "f/stat_max": -1.0,
                         "goals": (wps[[w, w]] + 1e-4).tolist(), "curriculum/goal_p": 0.1 * i})
            recs.append({"env_steps": step, "wall_s": i + 0.5, "eval/success_rate": 0.1 * i})
        (sweep / m / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    out = tmp_path / "report"
    report.write(str(sweep), str(out), "t")
    with gzip.open(out / "000_default_s0.history.jsonl.gz", "rt") as f:
        hist = [json.loads(line) for line in f]
    # RFC 1952 header: no flags (so no file name) and MTIME 0, the same bytes for the same records
    assert (out / "000_default_s0.history.jsonl.gz").read_bytes()[3:8] == bytes(5)
    assert len(hist) == 12 and {k for r in hist for k in r} == {
        "env_steps", "goals", "curriculum/goal_p", "eval/success_rate"}
    assert hist[0]["goals"] == wps[[1, 1]].tolist()  # 1e-4 rounded away
    for member in (0, 1):
        print_history(str(sweep), member, 2000)
        from_logs = capsys.readouterr().out
        print_history(str(out), member, 2000)
        assert capsys.readouterr().out == from_logs and "| 0–2,000 | 1 |" in from_logs
    with pytest.raises(SystemExit, match="holds 2 member logs"):
        print_history(str(out), 2, 2000)


def test_probe_fall_back_against_a_loop():
    """The largest fall-back: a plain loop over the windows of 5 rounds' means, each against
    the best mean before it, on a random walk with a planted retreat."""
    from experiments.probe_curriculum import fall_back

    rng = np.random.default_rng(0)
    pos = np.concatenate([np.linspace(0, 16, 40), np.linspace(16, 6, 10), np.linspace(6, 24, 30)])
    pos = pos + rng.normal(0, 0.5, pos.shape)
    steps = 6000 * np.arange(1, len(pos) + 1)
    best, drop, at = -np.inf, 0.0, None
    for i in range(len(pos) - 4):
        mean = sum(pos[i:i + 5]) / 5
        best = max(best, mean)
        if best - mean > drop:
            drop, at = best - mean, steps[i + 4]
    got = fall_back(steps, pos)
    assert 8.0 < drop < 11.0  # the planted retreat of 10, smoothed
    assert got["drop"] == pytest.approx(drop) and got["at"] == at
    assert got["end"] == pytest.approx(np.mean(pos[-5:]))
    assert fall_back(steps, np.arange(80.0))["drop"] == 0.0  # moving forward only
    assert np.isnan(fall_back(steps[:4], pos[:4])["drop"])


def test_probe_corner_shares_by_hand():
    """The goals in each corner pocket of the goal box, counted by hand on [−2, 10]²."""
    from experiments.probe_curriculum import corner_shares

    goals = np.array([[9.6, -1.9], [8.6, 8.6], [8.4, 9.9], [-1.0, -0.4], [4.0, 4.0],
                      [-2.0, 10.0], [10.0, 10.0], [-0.6, -2.0]])
    # (8.4, 9.9): x 1.6 from 10; (−1, −0.4): y 1.6 from −2; the middle: near none
    got = corner_shares(goals, np.array([-2.0, -2.0]), np.array([10.0, 10.0]))
    assert got == {(-2.0, -2.0): 1 / 8, (-2.0, 10.0): 1 / 8, (10.0, -2.0): 1 / 8,
                   (10.0, 10.0): 2 / 8}
    assert all(np.isnan(v) for v in corner_shares(goals[:0], np.zeros(2), np.ones(2)).values())


def test_probe_cell_balanced_negatives():
    """The probe's balanced draw: each visited cell equally likely, its goals sharing that
    share, empty slots never (hand-computed shares; cells of side 2 over x, y only)."""
    from experiments.probe_curriculum import cell_balanced_logits

    ag = np.array([[0.5, 0.5, 9.0],  # cell (0, 0): one goal
                   [2.1, 0.2, 0.0], [3.9, 1.9, 5.0], [2.0, 0.0, -1.0],  # cell (1, 0): three
                   [-0.1, 0.5, 0.0],  # cell (-1, 0): one
                   [0.5, 0.5, 0.0], [7.0, 7.0, 7.0]])  # slots beyond the size: empty
    p = np.exp(cell_balanced_logits(ag, 5, 2.0))
    np.testing.assert_allclose(p, [1 / 3, 1 / 9, 1 / 9, 1 / 9, 1 / 3, 0, 0], rtol=1e-12)


def test_probe_reproposals_keep_the_program_class():
    """Each re-proposal is made by the probe's program factory (so a retrained variant's
    negatives hold there too) with its one config change."""
    import dataclasses
    from types import SimpleNamespace

    from experiments.probe_curriculum import proposals
    from outpace_jax.config import TrainConfig

    made = []

    class Stub:
        def __init__(self, config):
            self.config = config
            made.append(config)

        def propose(self, st):
            return SimpleNamespace(goals=np.full((2, 2), len(made))), {}

    base = Stub(TrainConfig(env="PointUMaze"))
    out = proposals(base, None, Stub)
    assert {k: v[0, 0] for k, v in out.items()} == {
        "no cap": 2, "cap": 3, "f term only": 4, "official form": 5,
        "official form, f term only": 6}
    changed = [{f.name: getattr(c, f.name) for f in dataclasses.fields(c)
                if getattr(c, f.name) != getattr(base.config, f.name)} for c in made[1:]]
    assert changed == [{}, {"cost_v_cap": True}, {"cost": "only_f"}, {"cost_form": "official"},
                       {"cost_form": "official", "cost": "only_f"}]
    # an official-form run's other form is the paper's
    made.clear()
    official = Stub(TrainConfig(env="PointUMaze", cost_form="official"))
    assert list(proposals(official, None, Stub))[3:] == ["paper form", "paper form, f term only"]
    assert made[4].cost_form == made[5].cost_form == "paper"  # made[0]: the run's program


@pytest.mark.parametrize("argv, match", [
    (["--rewards", "--path"], "--rewards prints only its own table; drop --path"),
    (["--history", "5000", "--step", "100", "--cnml-epochs", "2"],
     "--history prints only its own table; drop --cnml-epochs, --step"),
])
def test_probe_modes_refuse_the_others_flags(monkeypatch, tmp_path, argv, match):
    """A flag of another mode is an error naming it, before anything is read."""
    from experiments import probe_curriculum

    monkeypatch.setattr("sys.argv", ["probe_curriculum", str(tmp_path), *argv])
    with pytest.raises(SystemExit, match=match):
        probe_curriculum.main()
