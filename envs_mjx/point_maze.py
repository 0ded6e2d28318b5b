"""MJX point mazes of OUTPACE: `PointUMaze`, `PointNMaze`, `PointSpiralMaze` (REFERENCE §1.1).

The agent is a point (sphere r = 0.5 plus a non-colliding "arrow" box) on slide-x, slide-y and
hinge-z joints. A step is kinematic, as in the reference env:

    a1 clipped to ±turn_clip (default 1: the policy's range, applied unclipped as in the reference;
    the action box a1 ∈ [−0.25, 0.25] only shapes random warm-up actions);
    θ ← wrap(θ + a1) into [−π, π] (once);  x ← x + cos θ·a0;  y ← y + sin θ·a0;
    qvel ← clip(qvel, ±10);  one MuJoCo step (dt 0.02);
    manual wall check on the move old→new (lines 0.4 outside the wall faces): at the nearest
    crossing p the new position becomes p + 0.8·(reflect(new) − p); if the move old→that still
    crosses a line, the point stays at old. MuJoCo wall contacts stay active too.

Observation [x, y, θ, vx, vy, ω]; achieved goal (x, y).

Physics choices for speed (each is a config field; `REFERENCE_PHYSICS` restores the reference
model's choices):

- Walls: the outer ring of wall cells is 4 inward-facing planes and the inner wall cells are
  merged into few boxes (U 1, N 2, Spiral 3) — the free space is unchanged (tested). The
  reference has one box per wall cell (16 / 22 / 32 boxes); in MJX every candidate pair costs
  every step, so this is the main saving.
- Contact filtering: only the sphere collides (with floor and walls); the arrow box keeps its
  mass but has contype = conaffinity = 0, walls and floor never collide with each other.
- Integrator: **Euler** (the reference uses RK4, ≈3× the cost in MJX). The motion is kinematic
  (positions are set, not integrated), so the integrator only shapes the small contact-induced
  velocities; `tests/test_point_maze.py::test_euler_matches_reference_physics_outcomes` (slow)
  runs the same scripted episodes under these fast physics and under REFERENCE_PHYSICS (RK4,
  per-cell boxes, arrow collisions, default solver) and checks that success and the
  first-success step agree.
- Solver: Newton, 2 iterations, 4 line-search iterations, dense Jacobian, eulerdamp off (there is
  no joint damping, so eulerdamp would do nothing but cost). `max_contact_points` = 3 keeps the
  deepest 3 contacts: the floor and at most 2 walls (a corner) are all that a sphere of
  diameter 1 can touch in a 4-unit corridor, even pushed 1.1 deep into one wall by a kinematic
  move. It shrinks the constraint problem from 6–8 contacts (U–Spiral) to 3.

Measured on 2 CPU cores (256 envs × 50 steps, `experiments/bench_envs.py --set ...`),
env steps/s U / Spiral: default 37k / 33k; max_contact_points 4: 34k / 30k; no cap: 27k / 22k;
no floor contact: no gain; walls="cells": 25k / 20k; integrator="rk4": 9.0k / 8.6k.

Faithfulness (slow test above, 32 scripted episodes per maze): success 32/32 under both physics,
first-success steps identical (U 33, N 59, Spiral 83; mean gap 0). Not reproduced: states in
wall-pushing episodes, where the physics step meets a deep contact before the manual check
pulls the point back; there the mean |velocity| in the observation is ≈ 3.9 (fast) vs ≈ 1.6
(reference) in the U maze, most of it from the merged wall geometry (walls="cells": 2.3).

Solver iterations: 2 Newton / 4 line-search iterations instead of 4 / 8 change
none of the figures above beyond noise — scripted success and first-success steps identical in
all three mazes; wall-pushing mean |velocity| U / N / Spiral 3.69 / 3.54 / 3.50 (4 / 8: 3.93 /
3.93 / 3.56; reference 1.61 / 1.66 / 1.70), |Δxy| to the reference after 10 wall-pushing steps
0.059 / 0.059 / 0.087 (4 / 8: 0.051 / 0.051 / 0.077) — and raise the full env step on an H200
from 25.6M to 42.4M env steps/s at 131,072 envs: the Newton solver's batched Cholesky
(potrf + trsm) was 40% of the GPU time.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from envs_mjx import base
from envs_mjx.maze_layout import LAYOUTS, MazeLayout, OnMaze

__all__ = ["PointMazeConfig", "PointMazeEnv", "MAZES", "REFERENCE_PHYSICS", "build_mjcf"]


@dataclasses.dataclass(frozen=True)
class MazeFacts:
    """Per-maze constants of REFERENCE §1."""

    layout: str
    horizon: int
    final_goal: tuple[float, float]
    goal_low: tuple[float, float]
    goal_high: tuple[float, float]


MAZES: dict[str, MazeFacts] = {
    "PointUMaze": MazeFacts(LAYOUTS["U"], 100, (0.0, 8.0), (-2.0, -2.0), (10.0, 10.0)),
    "PointNMaze": MazeFacts(LAYOUTS["N"], 100, (8.0, 16.0), (-2.0, -2.0), (10.0, 18.0)),
    "PointSpiralMaze": MazeFacts(
        LAYOUTS["Spiral"], 200, (8.0, -8.0), (-10.0, -10.0), (10.0, 10.0)
    ),
}


@dataclasses.dataclass(frozen=True)
class PointMazeConfig:
    """Static physics options of a point maze (defaults: fast MJX physics, see module doc)."""

    integrator: str = "euler"  # "euler" | "rk4" (reference)
    walls: str = "merged"  # "merged": 4 planes + merged boxes | "cells": a box per wall cell
    arrow_collides: bool = False  # reference: True
    floor_contact: bool = True
    solver: str = "Newton"  # or "CG" (no factorisation)
    solver_iterations: int = 2  # reference (MuJoCo default): 100; see the slow physics test
    ls_iterations: int = 4  # reference (MuJoCo default): 50
    max_contact_points: int = 3  # −1: no cap (reference)
    eulerdamp: bool = False
    wall_radius: float = 0.4  # manual check: lines this far outside the wall faces
    restitution: float = 0.8
    reset_noise: float = 0.1  # qpos ~ U(±noise), qvel ~ N(0, noise²)
    horizon: int | None = None  # None: the maze's horizon (REFERENCE §1)
    # The turn a1 that reaches the physics is clipped to ±turn_clip. The action box is
    # a1 ∈ [−0.25, 0.25] (random warm-up actions), but the reference applies its policy's
    # output, clamped to [−1, 1], unclipped: 1.0 reproduces that (a 90° turn in 2 steps);
    # 0.25 confines the policy to the box (three quarters of its turn range then do nothing).
    turn_clip: float = 1.0

    def __post_init__(self):
        if self.integrator not in ("euler", "rk4"):
            raise ValueError(f"integrator {self.integrator!r} not in ('euler', 'rk4')")
        if self.walls not in ("merged", "cells"):
            raise ValueError(f"walls {self.walls!r} not in ('merged', 'cells')")
        base.check_solver(self.solver, self.solver_iterations, self.ls_iterations)
        if self.horizon is not None and self.horizon < 1:
            raise ValueError(f"horizon {self.horizon} must be ≥ 1")
        if not 0.0 < self.turn_clip <= math.pi:
            raise ValueError(f"turn_clip {self.turn_clip} must be in (0, π]")


# The reference env's physics (slow in MJX): make(name, **REFERENCE_PHYSICS).
REFERENCE_PHYSICS: dict[str, Any] = dict(
    integrator="rk4",
    walls="cells",
    arrow_collides=True,
    solver="Newton",
    solver_iterations=100,
    ls_iterations=50,
    max_contact_points=-1,
    eulerdamp=True,
)


def _f(*v: float) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def build_mjcf(layout: MazeLayout, cfg: PointMazeConfig) -> str:
    """MJCF of the maze and the point agent as a string."""
    ex0, ey0, ex1, ey1 = layout.extent
    cx, cy = (ex0 + ex1) / 2, (ey0 + ey1) / 2
    hx, hy = (ex1 - ex0) / 2, (ey1 - ey0) / 2
    walls = []
    # Walls and floor are static: they only receive contacts (conaffinity), never initiate them,
    # so wall-wall and wall-floor pairs are filtered out.
    wall_attr = 'contype="0" conaffinity="1" rgba="0.7 0.5 0.3 1"'
    if cfg.walls == "merged":
        mw = layout.mjx_walls()
        ix0, iy0, ix1, iy1 = mw.interior
        icx, icy = (ix0 + ix1) / 2, (iy0 + iy1) / 2
        for k, ((px, py), (nx, ny)) in enumerate(mw.planes):
            pos = (px if nx != 0 else icx, py if ny != 0 else icy, 1.0)
            walls.append(
                f'<geom name="wall_plane{k}" type="plane" pos="{_f(*pos)}" '
                f'zaxis="{_f(nx, ny, 0.0)}" size="{_f(max(hx, hy), 1.0, 0.1)}" {wall_attr}/>'
            )
        boxes = mw.boxes
    else:
        boxes = layout.wall_cells
    for k, (x0, y0, x1, y1) in enumerate(boxes):
        walls.append(
            f'<geom name="wall_box{k}" type="box" pos="{_f((x0 + x1) / 2, (y0 + y1) / 2, 1.0)}" '
            f'size="{_f((x1 - x0) / 2, (y1 - y0) / 2, 1.0)}" {wall_attr}/>'
        )
    integrator = {"euler": "Euler", "rk4": "RK4"}[cfg.integrator]
    eulerdamp = "enable" if cfg.eulerdamp else "disable"
    floor_aff = 1 if cfg.floor_contact else 0
    arrow = 1 if cfg.arrow_collides else 0
    custom = (
        f'<custom><numeric name="max_contact_points" data="{cfg.max_contact_points}"/></custom>'
        if cfg.max_contact_points > 0
        else ""
    )
    wall_xml = "\n    ".join(walls)
    return f"""<mujoco model="point_maze">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.02" integrator="{integrator}" solver="{cfg.solver}" jacobian="dense"
          iterations="{cfg.solver_iterations}" ls_iterations="{cfg.ls_iterations}">
    <flag eulerdamp="{eulerdamp}"/>
  </option>
  {custom}
  <default>
    <geom friction="1 0.5 0.5" density="100" condim="3"/>
    <joint damping="0" limited="false" armature="0"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" pos="{_f(cx, cy, 0.0)}" size="{_f(hx, hy, 0.1)}"
          contype="0" conaffinity="{floor_aff}" rgba="0.8 0.9 0.8 1"/>
    {wall_xml}
    <body name="torso" pos="0 0 0">
      <joint name="ballx" type="slide" axis="1 0 0"/>
      <joint name="bally" type="slide" axis="0 1 0"/>
      <joint name="rot" type="hinge" axis="0 0 1"/>
      <geom name="pointbody" type="sphere" size="0.5" pos="0 0 0.5" solimp="0.9 0.99 0.001"
            contype="1" conaffinity="0"/>
      <geom name="pointarrow" type="box" size="0.5 0.1 0.1" pos="0.6 0 0.5"
            contype="{arrow}" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>
"""


class PointMazeEnv(OnMaze, base.GoalEnv):
    """A point maze as a `GoalEnv`; build with `envs_mjx.make("PointUMaze", **overrides)`."""

    def __init__(self, name: str, config: PointMazeConfig = PointMazeConfig()):
        if name not in MAZES:
            raise ValueError(f"unknown point maze {name!r}; known: {', '.join(MAZES)}")
        facts = MAZES[name]
        self.name = name
        self.config = config
        self.layout = MazeLayout.parse(facts.layout)
        self.spec = base.GoalEnvSpec(
            name=name,
            obs_size=6,
            action_size=2,
            goal_size=2,
            horizon=config.horizon or facts.horizon,
            success_radius=0.5,
            final_goal=facts.final_goal,
            goal_low=facts.goal_low,
            goal_high=facts.goal_high,
            action_low=(-1.0, -0.25),
            action_high=(1.0, 0.25),
            clip_low=(-1.0, -config.turn_clip),
            clip_high=(1.0, config.turn_clip),
        )
        self.mjcf = build_mjcf(self.layout, config)
        self.mj_model = mujoco.MjModel.from_xml_string(self.mjcf)
        # A local device: MJX's default, jax.devices()[0], is another process's in a
        # multi-process sweep.
        self.sys = mjx.put_model(self.mj_model, impl="jax", device=jax.local_devices()[0])
        self._data0 = mjx.make_data(self.sys, device=jax.local_devices()[0])
        lines = self.layout.wall_lines(config.wall_radius)
        self._line_centre = jnp.asarray(lines.centre)
        self._line_normal = jnp.asarray(lines.normal)
        self._line_tangent = jnp.asarray(lines.tangent)
        self._line_half = float(lines.half_length)

    @property
    def dt(self) -> float:
        return float(self.mj_model.opt.timestep)

    # ---- physics ----------------------------------------------------------------------------
    def _reset_physics(self, rng: jax.Array) -> tuple[Any, jax.Array, jax.Array]:
        k1, k2 = jax.random.split(rng)
        s = self.config.reset_noise
        qpos = jax.random.uniform(k1, (3,), jnp.float32, -s, s)
        qvel = s * jax.random.normal(k2, (3,), jnp.float32)
        # No mjx.forward here: step() runs forward first, and obs needs only qpos/qvel.
        d = self._data0.replace(qpos=qpos, qvel=qvel)
        return d, jnp.concatenate([qpos, qvel]), qpos[:2]

    def _step_physics(self, d: Any, action: jax.Array) -> tuple[Any, jax.Array, jax.Array]:
        qpos, qvel = d.qpos, d.qvel
        old_xy = qpos[:2]
        theta = qpos[2] + action[1]
        theta = jnp.where(
            theta > math.pi,
            theta - 2 * math.pi,
            jnp.where(theta < -math.pi, theta + 2 * math.pi, theta),
        )
        x = jnp.clip(qpos[0] + jnp.cos(theta) * action[0], -100.0, 100.0)
        y = jnp.clip(qpos[1] + jnp.sin(theta) * action[0], -100.0, 100.0)
        d = d.replace(qpos=jnp.stack([x, y, theta]), qvel=jnp.clip(qvel, -10.0, 10.0))
        d = mjx.step(self.sys, d)
        xy = self._wall_check(old_xy, d.qpos[:2])
        qpos = jnp.concatenate([xy, d.qpos[2:]])
        d = d.replace(qpos=qpos)
        return d, jnp.concatenate([qpos, d.qvel]), xy

    def _first_crossing(self, a: jax.Array, b: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Move a→b against the directed wall lines. a, b: [2] → (crosses: bool [], t: [] of the
        nearest crossing, line index: int []). A crossing goes from the free side (≥ 0) to the
        wall side (< 0) within the line's extent; the agent never sits on a wall side, so this
        equals the reference's undirected segment test, and a point lying exactly on a line can
        still move away from it."""
        s_a = jnp.sum((a[None] - self._line_centre) * self._line_normal, axis=-1)  # [L]
        s_b = jnp.sum((b[None] - self._line_centre) * self._line_normal, axis=-1)
        t = s_a / jnp.where(s_a - s_b > 0, s_a - s_b, 1.0)
        p = a[None] + t[:, None] * (b - a)[None]  # [L, 2]
        along = jnp.abs(jnp.sum((p - self._line_centre) * self._line_tangent, axis=-1))
        hit = (s_a >= 0) & (s_b < 0) & (along <= self._line_half)
        t = jnp.where(hit, t, jnp.inf)
        k = jnp.argmin(t)
        return jnp.any(hit), t[k], k

    def _wall_check(self, old: jax.Array, new: jax.Array) -> jax.Array:
        """old, new: [2] → the corrected new position [2] (manual collision of the reference)."""
        hit, t, k = self._first_crossing(old, new)
        p = old + t * (new - old)
        n = self._line_normal[k]
        s_new = jnp.sum((new - self._line_centre[k]) * n)
        reflected = new - 2.0 * s_new * n
        bounced = p + self.config.restitution * (reflected - p)
        bounced = jnp.where(hit, bounced, new)
        hit2, _, _ = self._first_crossing(old, bounced)
        return jnp.where(hit & hit2, old, bounced)


for _name in MAZES:
    base.register(_name, base.config_factory(_name, PointMazeEnv, PointMazeConfig))
