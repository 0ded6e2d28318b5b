"""MJX Sawyer peg envs of OUTPACE: `SawyerPegPush` and `SawyerPegPickPlace` (REFERENCE §1.3).

One scene, two final goals. A step (0.0125 s = 5 × 0.0025 s, Euler, Newton) does

    target ← clip(target + 0.01·a[:3], (−0.5, 0.2, 0.05), (0.5, 1.0, 0.5))   (the "mocap")
    finger ctrl ← (a3, −a3)

Raw observation (7): hand xyz, gripper opening clip(‖right − left end-effector‖ / 0.1, 0, 1),
pegHead xyz; the base class appends achieved goal (= pegHead) and goal → 13 (the "10" of
REFERENCE §1.3 counts hand, opening, peg, goal). Success ‖pegHead − goal‖ ≤ 0.05.

The scene keeps the task of the reference scene (metaworld-v2 Sawyer: mocap-welded 7-dof arm,
mesh gripper, box peg on a table inside retaining walls) while being cheap in MJX: 8 dofs and
three contact slots of one contact each. `REFERENCE_PHYSICS` (`contacts="boxes"`: pad boxes vs
peg box with the reference's condim 4 / solref / solimp, box-on-plane table, default solver)
keeps the reference's contact geometry; `tests/test_sawyer_peg.py` runs the scripted episodes
in both (native MuJoCo): pegHead trajectories agree within ≈ 1 mm, first successes to the step.
Every simplification versus the reference:

- **Arm → hand on three slide joints.** The reference welds a mocap body to the hand of a 7-dof
  arm (weld solref 0.02 1). Here the hand body rides on world-aligned slide joints x, y, z whose
  position servos track the target (ctrl[:3] = target, i.e. the mocap position). The weld is a
  critically damped spring of time constant 0.02 s; the servos give the same law per unit mass:
  kp = 2500·m, joint damping 100·m (m = 1.1 kg, hand + fingers; the reference arm's inertia is
  not modelled), gravity compensated (`gravcomp`). The hand keeps the mocap quat's orientation
  (1, 0, 1, 0: fingers down) exactly, built into the geometry; the weld lets it tilt slightly.
  No arm links, no arm or palm collisions.
- **Gripper.** As the reference: claws at hand y ∓0.05 (their end-effector sites give the
  opening: 1.0 when open), pads 0.003 inside them, boxes 0.045×0.003×0.015 turned by the quat
  (world half-extents x 0.015, y 0.003, z 0.045); r_close ∈ [0, 0.04], l_close ∈ [−0.03, 0]
  along +y, armature 100, damping 1000, position actuators kp 400, ctrl ±1. Fully closed the
  pads' inner faces are 0.018 apart, narrower than the peg (0.03): a held peg is squeezed with
  the fingers at their limits (opening ≈ 0.30), in the reference geometry too.
- **Hand point.** "hand xyz" is the servoed hand point (the reference observes the end-effector
  centre, which its mesh model puts ≈ 4 mm below the welded hand). The pads' centres are 0.005
  below it, so at the lowest target z = 0.05 their bottoms touch the table top (z = 0) and they
  span the peg's height; no pad ↔ table contact is needed. A peg lying on the table (top z 0.03)
  cannot reach the hand above the pads (z ≥ 0.09); no pad ↔ pad contact.
- **Peg → three slide joints.** The reference peg is a free body with mass 0.1 and rotational
  inertia 1e5 ("practically translation-only"); here it is exactly translation-only (slide x,
  y, z, damping 0.005, mass 0.1). With nothing in the scene rotating, the next three items are
  exact up to the stated approximations:
- **Walls → joint limits.** The retaining walls (inner faces at x = ±0.69, y = 0.21 / 0.99) are
  the limits of the peg's x / y joints (peg centre x ∈ ±0.57, y ∈ [0.225, 0.975]). Like the
  reference's walls they act on the peg only; they are frictionless and infinitely tall (the
  reference's are 0.12 tall, so a peg carried higher could cross them, at y only: the hand's x
  range keeps a carried peg inside x = ±0.65). Soft like contacts: ≈ 5 mm deep under the
  hand's full push. Visual wall boxes are kept (no collision).
- **Peg ↔ table → one sphere contact.** A translating box on a plane needs one contact: a sphere
  of radius 0.015 (the peg's half-height) at the peg centre vs the table plane gives the same
  support height and friction (1). The reference's box-on-plane has up to 4 contacts, whose
  positions only matter for torques.
- **Pads ↔ peg → one sphere contact per pad.** Two non-rotating boxes touch exactly when the pad
  centre enters the Minkowski sum of the two boxes. Each pad collides through a sphere of radius
  0.003 (its half-thickness) at its centre against an invisible peg box of half-size peg + pad −
  0.003 = (0.132, 0.015, 0.057): the sum with its edges rounded by 3 mm, the only geometric
  difference. Friction 2 and solref 0.01 1 as the reference pads; condim 3 (torsional friction
  needs rotation; the reference: 4).
- **One contact as stiff as four.** A soft contact's regulariser is per row, so the reference's
  4 parallel box contacts are stiffer than one. Each single contact (pads, table) and the wall
  limits get solimp d0, dmax with (1 − d)/d divided by 4 (`_stacked_solimp`): pads (0.95, 0.99)
  → (0.9875, 0.9975), table and walls (0.9, 0.95) → (0.973, 0.987).
- **Settled reset.** The reference simulates settling steps per reset; here the rest state (hand
  at (0.4, 0.8, 0.2) with its target there, fingers open, peg dropped from z 0.02 onto the
  table) is simulated once with native MuJoCo at construction (`settle_steps`, velocities then
  zeroed), and reset = that state with the peg's x, y shifted by U(±0.05) and the peg's
  kinematic fields shifted with it (exact for a translation); `_reset_physics` runs no physics.
- **Observation from qpos.** Positions are read from qpos (exact for slide joints), i.e. after the
  last physics substep; `site_xpos` of an MJX step lags one substep behind. The sites pegHead
  (−0.1, 0, 0), pegGrasp (0.03, 0, 0.01) and the end-effector sites are kept for rendering.
- **Solver.** Newton, 2 iterations and 2 line-search iterations (native MuJoCo: 3 / 2 already
  match 100 / 50 to 1e-4 in the scripted episodes; 1 Newton iteration is unstable; 2 / 2 passes
  every test of tests/test_sawyer_peg.py, scripted push and pick&place included). Under `vmap`
  MJX's line search is a scan whose `cond` becomes a select, so every line-search iteration is
  paid every Newton iteration: `ls_iterations` is a direct cost factor (one H200, 32,768 envs:
  4 / 4 2.67M env steps/s, 2 / 2 4.02M). Pyramidal cones, dense
  Jacobian, no contact margin (the reference pads: 0.001); `max_contact_points` = 3 (all there
  are). Joint damping is explicit
  (eulerdamp off, ≈ 30 % faster on CPU; the stiffest term, the hand's damping, has
  c·dt/m = 0.25, well inside explicit stability): the scripted pegHead trajectories move by
  ≤ 5 mm and first successes by ≤ 1 step versus implicit damping.

Goal space (`goal_bounds`): "reachable" (default) is where pegHead can be: x ∈ [−0.67, 0.47]
(peg centre x ∈ ±0.57, head 0.1 behind it), y ∈ [0.225, 0.975], z ∈ [0.015, 0.5] (resting on
the table up to the hand's highest target); "reference" is the reference env's goal space
(−0.6, 0.2, 0.01478)…(0.6, 1.0, 0.4).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs_mjx import base

__all__ = [
    "GOAL_BOUNDS",
    "HAND_INIT",
    "PEG_INIT",
    "REFERENCE_PHYSICS",
    "TASKS",
    "TWO_SUBSTEPS",
    "SawyerPegConfig",
    "SawyerPegEnv",
    "build_mjcf",
    "observe",
    "observe_np",
    "settled_state",
]

# ---- constants of the scene (REFERENCE §1.3) -------------------------------------------------
HAND_INIT = (0.4, 0.8, 0.2)
PEG_INIT = (0.4, 0.8, 0.02)  # peg body (centre) before settling
MOCAP_LOW = (-0.5, 0.2, 0.05)
MOCAP_HIGH = (0.5, 1.0, 0.5)
PEG_HALF = (0.12, 0.015, 0.015)
PAD_HALF = (0.015, 0.003, 0.045)  # world axes (reference box 0.045×0.003×0.015 turned by quat)
PAD_Z = -0.005  # pad centres below the hand point: bottoms at hand z − 0.05
CLAW_Y = 0.05  # |y| of the claws (end-effector sites) when open (q = 0), as the reference
PAD_Y_OPEN = 0.047  # |y| of the pad centres when open: 0.003 inside the claws, as the reference
PEG_HEAD = (-0.1, 0.0, 0.0)
PEG_GRASP = (0.03, 0.0, 0.01)
WALL_X = 0.69  # inner faces of the retaining walls
WALL_Y = (0.21, 0.99)
WALL_HEIGHT = 0.12
HAND_MASS = 1.0
FINGER_MASS = 0.05
WELD_OMEGA2 = 2500.0  # weld solref (0.02, 1): stiffness per unit mass 1/tc² …
WELD_DAMP = 100.0  # … and damping per unit mass 2/tc


@dataclasses.dataclass(frozen=True)
class TaskFacts:
    final_goal: tuple[float, float, float]


TASKS: dict[str, TaskFacts] = {
    "SawyerPegPush": TaskFacts((-0.3, 0.4, 0.02)),
    "SawyerPegPickPlace": TaskFacts((-0.3, 0.4, 0.2)),
}

GOAL_BOUNDS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "reachable": (
        (-WALL_X + PEG_HALF[0] + PEG_HEAD[0], WALL_Y[0] + PEG_HALF[1], PEG_HALF[2]),
        (WALL_X - PEG_HALF[0] + PEG_HEAD[0], WALL_Y[1] - PEG_HALF[1], MOCAP_HIGH[2]),
    ),
    "reference": ((-0.6, 0.2, 0.01478), (0.6, 1.0, 0.4)),
}


@dataclasses.dataclass(frozen=True)
class SawyerPegConfig:
    """Static options of the Sawyer peg scene (defaults: REFERENCE §1.3 with fast MJX physics)."""

    frame_skip: int = 5
    timestep: float = 0.0025
    solver: str = "Newton"  # or "CG" (no factorisation)
    solver_iterations: int = 2  # MuJoCo default: 100
    ls_iterations: int = 2  # MuJoCo default: 50
    peg_noise: float = 0.05  # peg x, y ~ U(±peg_noise) around (0.4, 0.8)
    horizon: int = 200
    success_radius: float = 0.05
    settle_steps: int = 400  # native-MuJoCo physics steps of the precomputed rest state
    # "spheres": the fast contact model of the module docstring (3 slots);
    # "boxes": the reference's contact geometry (pad boxes vs peg box, condim 4, box-on-plane
    # table), 12 slots, for checking the fast model against it.
    contacts: str = "spheres"
    eulerdamp: bool = False  # implicit joint damping in the Euler step (MuJoCo default: on)
    goal_bounds: str = "reachable"  # "reachable" | "reference" (see the module docstring)

    def __post_init__(self):
        if self.frame_skip < 1:
            raise ValueError(f"frame_skip {self.frame_skip} must be ≥ 1")
        if not self.timestep > 0:
            raise ValueError(f"timestep {self.timestep} must be > 0")
        base.check_solver(self.solver, self.solver_iterations, self.ls_iterations)
        if not 0 <= self.peg_noise <= 0.1:
            raise ValueError(f"peg_noise {self.peg_noise} must be in [0, 0.1]")
        if self.horizon < 1:
            raise ValueError(f"horizon {self.horizon} must be ≥ 1")
        if not self.success_radius > 0:
            raise ValueError(f"success_radius {self.success_radius} must be > 0")
        if self.contacts not in ("spheres", "boxes"):
            raise ValueError(f"contacts {self.contacts!r} not in ('spheres', 'boxes')")
        if self.goal_bounds not in GOAL_BOUNDS:
            raise ValueError(f"goal_bounds {self.goal_bounds!r} not in {tuple(GOAL_BOUNDS)}")
        if self.settle_steps < 1:
            raise ValueError(f"settle_steps {self.settle_steps} must be ≥ 1")


# The reference's contact geometry and solver (slow in MJX): make(name, **REFERENCE_PHYSICS).
REFERENCE_PHYSICS: dict[str, Any] = dict(
    contacts="boxes", solver="Newton", solver_iterations=100, ls_iterations=50, eulerdamp=True
)
# The same 0.0125 s env step as 2 physics steps of 0.00625 s instead of 5 of 0.0025: for
# training rollouts of one env per member, where each MJX step costs the same GPU latency
# whatever the batch, so the env step costs 2 of them instead of 5. The pads' contact time
# constant (solref 0.01) is then below MuJoCo's floor of 2·dt and acts as 0.0125 (slightly
# softer pads). Measured in native MuJoCo on the scripted episodes against REFERENCE_PHYSICS
# (tests/test_sawyer_peg.py): pegHead within 3.4 mm over pick&place and push episodes (the
# default 5 substeps: 1.5 mm), the same first-success steps, end states within 0.1 mm, and the
# wall pushes end within 6.4 mm (default: 5.0 mm); a pushed peg bobs up to 2.1 mm off the table
# in MJX (default 0.6 mm). Random-action episodes move the peg past the curriculum pool's 0.02
# threshold as often (31 / 1,000; default 30 / 1,000). Trainer: --env-options frame_skip=2
# timestep=0.00625.
TWO_SUBSTEPS: dict[str, Any] = dict(frame_skip=2, timestep=0.00625)


def _f(*v: float) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def _stacked_solimp(solimp: tuple[float, float, float], n: int) -> tuple[float, float, float]:
    """solimp (d0, dwidth, width) of one contact as stiff as `n` identical parallel ones: the
    constraint regulariser R ∝ (1 − d)/d adds like parallel springs, so (1 − d)/d is divided by n.
    """

    def stack(d: float) -> float:
        return 1.0 / (1.0 + (1.0 - d) / d / n)

    return stack(solimp[0]), stack(solimp[1]), solimp[2]


def build_mjcf(cfg: SawyerPegConfig) -> str:
    """MJCF of the scene as a string (see the module docstring for the design)."""
    m_total = HAND_MASS + 2 * FINGER_MASS
    kp_hand = WELD_OMEGA2 * m_total
    damp_hand = WELD_DAMP * m_total
    px, py, pz = PEG_HALF
    ax, ay, az = PAD_HALF
    r = PAD_HALF[1]
    pad_in = CLAW_Y - PAD_Y_OPEN
    pad_imp = _f(*_stacked_solimp((0.95, 0.99, 0.01), 4))
    table_imp = _f(*_stacked_solimp((0.9, 0.95, 0.001), 4))
    wall_imp = table_imp  # a box against a wall box: up to 4 contacts in the reference
    coll = (px + ax - r, py + ay - r, pz + az - r)
    peg_x = (-WALL_X + px, WALL_X - px)
    peg_y = (WALL_Y[0] + py, WALL_Y[1] - py)
    if cfg.contacts == "spheres":
        contact_xml = f"""<custom><numeric name="max_contact_points" data="3"/></custom>
  <contact>
    <pair geom1="table" geom2="peg_table_col" condim="3" friction="1 1 0.005 0.0001 0.0001"
          solimp="{table_imp}"/>
    <pair geom1="rightpad_col" geom2="peg_pad_col" condim="3" friction="2 2 0.1 0.002 0.002"
          solref="0.01 1" solimp="{pad_imp}"/>
    <pair geom1="leftpad_col" geom2="peg_pad_col" condim="3" friction="2 2 0.1 0.002 0.002"
          solref="0.01 1" solimp="{pad_imp}"/>
  </contact>"""
    else:
        contact_xml = """<contact>
    <pair geom1="table" geom2="peg_geom" condim="3" friction="1 1 0.005 0.0001 0.0001"/>
    <pair geom1="rightpad_geom" geom2="peg_geom" condim="4" friction="2 2 0.1 0.002 0.002"
          solref="0.01 1" solimp="0.95 0.99 0.01"/>
    <pair geom1="leftpad_geom" geom2="peg_geom" condim="4" friction="2 2 0.1 0.002 0.002"
          solref="0.01 1" solimp="0.95 0.99 0.01"/>
  </contact>"""
    wt = 0.01  # visual wall half-thickness, outside the inner faces
    wh = WALL_HEIGHT / 2
    walls = [
        ((-WALL_X - wt, 0.6, wh), (wt, 0.4, wh)),
        ((WALL_X + wt, 0.6, wh), (wt, 0.4, wh)),
        ((0.0, WALL_Y[0] - wt, wh), (0.7, wt, wh)),
        ((0.0, WALL_Y[1] + wt, wh), (0.7, wt, wh)),
    ]
    wall_xml = "\n    ".join(
        f'<geom name="wall{i}" type="box" pos="{_f(*p)}" size="{_f(*s)}" group="1" '
        'rgba="0.6 0.5 0.4 0.5"/>'
        for i, (p, s) in enumerate(walls)
    )
    return f"""<mujoco model="sawyer_peg">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.timestep:.6g}" integrator="Euler" solver="{cfg.solver}" cone="pyramidal"
          jacobian="dense" iterations="{cfg.solver_iterations}"
          ls_iterations="{cfg.ls_iterations}">
    <flag eulerdamp="{"enable" if cfg.eulerdamp else "disable"}"/>
  </option>
  <default>
    <geom contype="0" conaffinity="0" condim="3" margin="0"/>
    <joint limited="false" armature="0"/>
  </default>
  <worldbody>
    <geom name="table" type="plane" pos="0 0.6 0" size="0.7 0.4 0.01" rgba="0.8 0.8 0.8 1"/>
    {wall_xml}
    <body name="hand" pos="0 0 0" gravcomp="1">
      <joint name="hand_x" type="slide" axis="1 0 0" damping="{damp_hand:.6g}"/>
      <joint name="hand_y" type="slide" axis="0 1 0" damping="{damp_hand:.6g}"/>
      <joint name="hand_z" type="slide" axis="0 0 1" damping="{damp_hand:.6g}"/>
      <inertial pos="0 0 0" mass="{HAND_MASS}" diaginertia="0.01 0.01 0.01"/>
      <geom name="palm" type="box" pos="0 0 0.06" size="0.02 0.05 0.02" group="1"
            rgba="0.3 0.3 0.35 1"/>
      <site name="hand_site" pos="0 0 0" size="0.005"/>
      <body name="rightclaw" pos="{_f(0, -CLAW_Y, PAD_Z)}" gravcomp="1">
        <joint name="r_close" type="slide" axis="0 1 0" range="0 0.04" limited="true"
               armature="100" damping="1000"/>
        <inertial pos="0 0 0" mass="{FINGER_MASS}" diaginertia="1e-4 1e-4 1e-4"/>
        <geom name="rightpad_geom" type="box" pos="{_f(0, pad_in, 0)}" size="{_f(ax, ay, az)}"
              group="1" rgba="0.9 0.2 0.2 1"/>
        <geom name="rightpad_col" type="sphere" pos="{_f(0, pad_in, 0)}" size="{r:.6g}" group="3"/>
        <site name="rightEndEffector" pos="0 0 0" size="0.004"/>
      </body>
      <body name="leftclaw" pos="{_f(0, CLAW_Y, PAD_Z)}" gravcomp="1">
        <joint name="l_close" type="slide" axis="0 1 0" range="-0.03 0" limited="true"
               armature="100" damping="1000"/>
        <inertial pos="0 0 0" mass="{FINGER_MASS}" diaginertia="1e-4 1e-4 1e-4"/>
        <geom name="leftpad_geom" type="box" pos="{_f(0, -pad_in, 0)}" size="{_f(ax, ay, az)}"
              group="1" rgba="0.2 0.2 0.9 1"/>
        <geom name="leftpad_col" type="sphere" pos="{_f(0, -pad_in, 0)}" size="{r:.6g}" group="3"/>
        <site name="leftEndEffector" pos="0 0 0" size="0.004"/>
      </body>
    </body>
    <body name="peg" pos="0 0 0">
      <joint name="peg_x" type="slide" axis="1 0 0" range="{_f(*peg_x)}" limited="true"
             damping="0.005" solimplimit="{wall_imp}"/>
      <joint name="peg_y" type="slide" axis="0 1 0" range="{_f(*peg_y)}" limited="true"
             damping="0.005" solimplimit="{wall_imp}"/>
      <joint name="peg_z" type="slide" axis="0 0 1" damping="0.005"/>
      <inertial pos="0 0 0" mass="0.1" diaginertia="1e5 1e5 1e5"/>
      <geom name="peg_geom" type="box" size="{_f(px, py, pz)}" group="1" rgba="0.3 1 0.3 1"/>
      <geom name="peg_table_col" type="sphere" size="{pz:.6g}" group="3"/>
      <geom name="peg_pad_col" type="box" size="{_f(*coll)}" group="3"/>
      <site name="pegHead" pos="{_f(*PEG_HEAD)}" size="0.01" rgba="0.8 0 0 1"/>
      <site name="pegGrasp" pos="{_f(*PEG_GRASP)}" size="0.005" rgba="0.8 0 0 1"/>
    </body>
  </worldbody>
  {contact_xml}
  <actuator>
    <position name="act_x" joint="hand_x" kp="{kp_hand:.6g}"/>
    <position name="act_y" joint="hand_y" kp="{kp_hand:.6g}"/>
    <position name="act_z" joint="hand_z" kp="{kp_hand:.6g}"/>
    <position name="r_close" joint="r_close" kp="400" ctrlrange="-1 1" ctrllimited="true"/>
    <position name="l_close" joint="l_close" kp="400" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>
"""


# qpos layout: hand x, y, z | r_close | l_close | peg x, y, z
_HAND = slice(0, 3)
_R, _L = 3, 4
_PEG = slice(5, 8)


def settled_state(mj_model: mujoco.MjModel, steps: int) -> mujoco.MjData:
    """Native-MuJoCo rest state: hand at HAND_INIT (target there), fingers open, peg dropped from
    PEG_INIT onto the table and left to settle for `steps` physics steps; velocities zeroed."""
    d = mujoco.MjData(mj_model)
    d.qpos[_HAND] = HAND_INIT
    d.qpos[_PEG] = PEG_INIT
    d.ctrl[:] = (*HAND_INIT, -1.0, 1.0)
    mujoco.mj_forward(mj_model, d)
    for _ in range(steps):
        mujoco.mj_step(mj_model, d)
    d.qvel[:] = 0.0
    d.qacc_warmstart[:] = 0.0
    d.time = 0.0
    mujoco.mj_forward(mj_model, d)
    return d


def observe(qpos: jax.Array) -> tuple[jax.Array, jax.Array]:
    """qpos: [8] → (raw obs [7], achieved goal = pegHead [3]); exact for the slide joints."""
    hand = qpos[_HAND]
    gap = 2.0 * CLAW_Y - qpos[_R] + qpos[_L]  # the end-effector sites differ in y only
    opening = jnp.clip(jnp.abs(gap) / 0.1, 0.0, 1.0)
    head = qpos[_PEG] + jnp.asarray(PEG_HEAD, qpos.dtype)
    return jnp.concatenate([hand, opening[None], head]), head


def observe_np(qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NumPy twin of `observe`: qpos [8] → (raw obs [7], pegHead [3])."""
    gap = 2.0 * CLAW_Y - qpos[_R] + qpos[_L]
    head = qpos[_PEG] + np.asarray(PEG_HEAD)
    opening = np.clip(abs(gap) / 0.1, 0.0, 1.0)
    return np.concatenate([qpos[_HAND], [opening], head]), head


class SawyerPegEnv(base.GoalEnv):
    """A Sawyer peg task as a `GoalEnv`; build with `envs_mjx.make("SawyerPegPush", **overrides)`
    or `envs_mjx.make("SawyerPegPickPlace", **overrides)`."""

    def __init__(self, name: str, config: SawyerPegConfig = SawyerPegConfig()):
        if name not in TASKS:
            raise ValueError(f"unknown Sawyer peg task {name!r}; known: {', '.join(TASKS)}")
        self.name = name
        self.config = config
        self.spec = base.GoalEnvSpec(
            name=name,
            obs_size=7,
            action_size=4,
            goal_size=3,
            horizon=config.horizon,
            success_radius=config.success_radius,
            final_goal=TASKS[name].final_goal,
            goal_low=GOAL_BOUNDS[config.goal_bounds][0],
            goal_high=GOAL_BOUNDS[config.goal_bounds][1],
            action_low=(-1.0,) * 4,
            action_high=(1.0,) * 4,
        )
        self.mjcf = build_mjcf(config)
        self.mj_model = mujoco.MjModel.from_xml_string(self.mjcf)
        # A local device: MJX's default, jax.devices()[0], is another process's in a
        # multi-process sweep.
        self.sys = mjx.put_model(self.mj_model, impl="jax", device=jax.local_devices()[0])
        self.mj_data0 = settled_state(self.mj_model, config.settle_steps)
        self._data0 = mjx.put_data(self.mj_model, self.mj_data0, impl="jax",
                                   device=jax.local_devices()[0])
        self._peg_body = self.mj_model.body("peg").id
        self._peg_geoms = np.nonzero(self.mj_model.geom_bodyid == self._peg_body)[0]
        self._peg_sites = np.nonzero(self.mj_model.site_bodyid == self._peg_body)[0]
        self._mocap_low = jnp.asarray(MOCAP_LOW, jnp.float32)
        self._mocap_high = jnp.asarray(MOCAP_HIGH, jnp.float32)

    @property
    def dt(self) -> float:
        """Seconds per env step."""
        return float(self.mj_model.opt.timestep) * self.config.frame_skip

    # ---- native-MuJoCo twin (for checks and prototyping; not jittable) ------------------------
    def native_data(self, qpos: np.ndarray | None = None) -> mujoco.MjData:
        """A native MjData at the settled rest state, optionally with `qpos` [8] (e.g. of an MJX
        reset state), hand target = hand position, velocities zero."""
        d = mujoco.MjData(self.mj_model)
        mujoco.mj_copyData(d, self.mj_model, self.mj_data0)
        if qpos is not None:
            d.qpos[:] = np.asarray(qpos, np.float64)
            mujoco.mj_forward(self.mj_model, d)
        return d

    def native_step(self, d: mujoco.MjData, action: np.ndarray) -> np.ndarray:
        """One env step on native MuJoCo data (in place), the same law as `_step_physics`.
        action: [4] → raw obs [7]."""
        a = np.clip(np.nan_to_num(np.asarray(action, np.float64)), -1.0, 1.0)
        d.ctrl[:3] = np.clip(d.ctrl[:3] + 0.01 * a[:3], MOCAP_LOW, MOCAP_HIGH)
        d.ctrl[3:5] = (a[3], -a[3])
        for _ in range(self.config.frame_skip):
            mujoco.mj_step(self.mj_model, d)
        return observe_np(d.qpos)[0]

    # ---- physics ----------------------------------------------------------------------------
    def _reset_physics(self, rng: jax.Array) -> tuple[Any, jax.Array, jax.Array]:
        s = self.config.peg_noise
        dxy = jax.random.uniform(rng, (2,), jnp.float32, -s, s)
        shift = jnp.concatenate([dxy, jnp.zeros((1,), jnp.float32)])
        d = self._data0
        qpos = d.qpos.at[_PEG].add(shift)
        # Kinematic fields of the (rigidly translated) peg moved too, so the state is consistent
        # for anyone reading it before the first step (step recomputes them from qpos anyway).
        d = d.replace(
            qpos=qpos,
            xpos=d.xpos.at[self._peg_body].add(shift),
            xipos=d.xipos.at[self._peg_body].add(shift),
            geom_xpos=d.geom_xpos.at[self._peg_geoms].add(shift[None, :]),
            site_xpos=d.site_xpos.at[self._peg_sites].add(shift[None, :]),
        )
        raw, ag = observe(qpos)
        return d, raw, ag

    def _step_physics(self, d: Any, action: jax.Array) -> tuple[Any, jax.Array, jax.Array]:
        target = jnp.clip(d.ctrl[:3] + 0.01 * action[:3], self._mocap_low, self._mocap_high)
        ctrl = jnp.concatenate([target, action[3:4], -action[3:4]])
        d = d.replace(ctrl=ctrl)

        def body(_, d):
            return mjx.step(self.sys, d)

        d = jax.lax.fori_loop(0, self.config.frame_skip, body, d)
        raw, ag = observe(d.qpos)
        return d, raw, ag


for _name in TASKS:
    base.register(_name, base.config_factory(_name, SawyerPegEnv, SawyerPegConfig))
