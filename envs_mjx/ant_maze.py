"""MJX `AntUMaze` ("Ant Locomotion", AntMazeSmall; REFERENCE §1.2): the gym ant in the U maze.

Model (written below as an MJCF string, `ant_maze_xml`):
  - the standard gym ant: joint defaults armature 1, damping 1, limited; geom defaults density 5,
    friction (1, .5, .5), margin 0.01, condim 3; torso sphere r 0.25 at z 0.75 on a free joint;
    per leg an `aux` capsule on the torso, an upper-leg capsule (hip, ±30°) and a lower-leg
    capsule (ankle, [30°, 70°] or [−70°, −30°]), all r 0.08; 8 motors, gear 30, ctrl ±1, in gym's
    actuator order (hip_4, ankle_4, hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3).
  - the U maze of `maze_layout` (cell 4): free space [−2, 10]² minus [−2, 6]×[2, 6]. The outer
    ring is 4 inward planes (x = −2, x = 10, y = −2, y = 10) and the inner wall one merged box of
    half-size (4, 2, 1) at (2, 4, 1) (`MazeLayout.mjx_walls`): the same free space as the
    reference's 18 wall cells. Walls are physical (no manual collision). No termination on flips.
  - raw obs = qpos[:15] ++ qvel[:14] (29); achieved goal = torso xy (qpos[:2]); success radius 1.0;
    horizon 300; final goal (0, 8); goal bounds [−2, 10]². Reset: qpos = qpos0 + U(±0.1),
    qvel = N(0, 0.1²) (qpos0: torso at (0, 0, 0.75), identity quaternion, all hinges 0, so the
    ankles start outside their limit range, as in the reference).
  - 0.05 s per env step, as the reference's 0.01 × frame skip 5; here 0.00625 × 8 (see below).

Physics options (MJX evaluates every candidate contact slot of every env every step, REFERENCE §3).
Each is an `AntUMazeConfig` field; `make(preset="official")` (`OFFICIAL`) restores the reference
physics: RK4, dt 0.01 × 5, every geom colliding, every contact slot, MuJoCo's default solver.
  - contact filtering (`contacts="fast"`) with contype/conaffinity bits (1 = floor, 2 = walls;
    ant geoms carry the contype, world geoms the conaffinity): only the torso sphere and the 4
    lower legs collide, with the floor and the walls; aux and upper-leg capsules collide with
    nothing (they still give mass and inertia); ant geoms never collide with each other (as in
    gym). 30 geom pairs, 54 candidate contacts; `contacts="all"`: 78 pairs, 150 candidates.
    Native MuJoCo gives the same task statistics with either (upper legs and aux capsules sit at
    torso height and never reach the floor or a wall before a foot or the torso does).
  - `max_contact_points=8` (MJX's custom numeric): the solver keeps the 8 most penetrating of
    the 54 candidates. Over 48 native episodes thrown at the walls with random actions, at most 4
    contacts were ever active at once (feet: one capsule end each). On a 2-core CPU
    (64 envs) the 8 slots run ≈ 4.7× faster than all 54 (651 vs 138 env steps/s).
  - integrator Euler at dt 0.00625 × frame skip 8. MJX's RK4 runs `forward` (collision + solve)
    4 times per physics step, i.e. 20 `forward`s per env step against 8 here (CPU, 64 envs:
    RK4 0.01×5 with the fast contacts 270 env steps/s, the default 651). Euler at the
    reference's dt 0.01 × 5 does not keep behaviour: it flips the ant (no termination, so the
    episode is lost). Flip rates, native MuJoCo, 128 episodes × 300 env steps, under the open-loop
    gait of the tests / under bang-bang random torques:
        reference (RK4 0.01×5, all contacts, 100 iterations)   0.8% / 1.6%
        RK4 0.01×5, these contacts and solver options          2.3% / 0.8%
        Euler 0.01×5                                            35%  / 7.8%
        Euler 0.05/7 × 7                                       3.9% / 1.6%
        Euler 0.05/8 × 8 (default)                             3.1% / 0.8%
        Euler 0.05/8 × 8, eulerdamp off                        3.9% / 1.6%
        Euler 0.05/8 × 8, ls_iterations 4                      4.7% / 0.8%
        Euler 0.05/8 × 8, 3 Newton iterations                  7.8% / 0.8%
    and the displacement statistics of the default match the reference's
    (tests/test_ant_maze.py::test_gait_matches_native_reference checks MJX against native RK4).
    implicitfast equals Euler here (damping is the only velocity-dependent force).
  - Newton solver, `solver_iterations=4`, `ls_iterations=8`, dense Jacobian (2 iterations flip
    the ant in 25% of 100-step gait episodes); damping integrated implicitly (MuJoCo's `eulerdamp`
    default; `eulerdamp=False` skips one 14×14 factorisation per physics step).

Implementation (`impl`): "jax" (MJX-JAX, the default) or "warp" (MuJoCo Warp through MJX, the
optional `warp` extra: warp-lang 1.18.0; CUDA GPUs, and CPUs through Warp's LLVM backend). Warp
keeps every active contact in one pool shared by the batch (`naconmax`, ≥ 8 per env; it ignores
`max_contact_points`; a pool too small makes Warp print "narrowphase overflow - please increase
… naconmax" and drop contacts) and `njmax` constraint rows per env, and stops each env's solver
at convergence. Preset "warp" runs the fast options on Warp with the reference's 100 / 50 solver
iterations: with 4 / 8 (not converged, and Warp and JAX differ in what they do then) its gait
drifted from the reference (64 episodes, CPU: mean displacement after 300 steps (−0.31, 0.35)
vs native (0.24, −0.02), ≈ 3 standard errors; 100 / 50: (−0.05, 0.23), MJX-JAX 4 / 8:
(−0.06, 0.15)), and it is slower on the GPU too. Env steps/s on one H100 (32,768 envs;
docs/RESULTS.md): JAX default 0.58M, preset "warp" **1.51M** (4 / 8 iterations 1.20M, CG
0.29M, 7 Euler substeps 1.72M), the reference physics (preset "official" on Warp) 0.62M;
131,072 envs: 1.74M (7 substeps 1.99M). Warp data has leaves without an env axis (the contact
pool), so batches are merged with `base.select`, never a plain `jax.tree.map(jnp.where, …)`.

Non-finite physics: if any of qpos/qvel becomes non-finite after a step, that env is reset to a
fresh random start inside `step` (its goal and step counter kept), and `metrics["nan_physics"]`
counts it, so rollouts never carry NaN. Starts draw their noise from `info["rng"]`, a per-env key
that `reset` seeds and `step` advances. Resets write qpos/qvel into a cached `mjx.Data` without a
`forward` pass (reset is evaluated for every env whenever a batched auto-reset runs); the derived
fields of a fresh `pipeline_state` (xpos, contacts, …) are those of the default pose until the
first step, while obs and achieved goal come from qpos/qvel only and are exact.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from envs_mjx.base import GoalEnv, GoalEnvSpec, State, check_solver, register, select
from envs_mjx.maze_layout import U_MAZE, MazeLayout, OnMaze

__all__ = [
    "AntUMazeConfig",
    "AntUMaze",
    "OFFICIAL",
    "PRESETS",
    "ant_maze_xml",
    "make",
    "U_LAYOUT",
]

# The U maze of the point mazes (REFERENCE §1.1, cell 4): free space [−2, 10]² minus [−2, 6]×[2, 6].
U_LAYOUT = MazeLayout.parse(U_MAZE)
WALL_HALF_HEIGHT = 1.0
TORSO_RADIUS = 0.25

_INTEGRATORS = {"euler": "Euler", "rk4": "RK4", "implicitfast": "implicitfast"}
_CONTACTS = ("fast", "all")
_IMPLS = ("jax", "warp")


@dataclasses.dataclass(frozen=True)
class AntUMazeConfig:
    """Static options of the ant U maze (see the module docstring for why each default)."""

    integrator: str = "euler"  # "euler" | "rk4" (reference) | "implicitfast"
    contacts: str = "fast"  # "fast": torso + lower legs only; "all": every ant geom (reference)
    max_contact_points: int = 8  # −1: keep every candidate contact
    solver: str = "Newton"  # or "CG" (no factorisation)
    solver_iterations: int = 4
    ls_iterations: int = 8
    eulerdamp: bool = True
    timestep: float = 0.00625  # 0.05 s per env step = timestep × frame_skip
    frame_skip: int = 8
    reset_noise: float = 0.1
    horizon: int = 300
    impl: str = "jax"  # MJX implementation: "jax" (MJX-JAX) or "warp" (MuJoCo Warp, CUDA/CPU)
    naconmax: int = 262_144  # warp: contact pool shared by all envs of a batch (≥ 8 × envs)
    njmax: int = 64  # warp: constraint rows per env (8 joint limits + 4 per contact)

    def __post_init__(self):
        if self.integrator not in _INTEGRATORS:
            raise ValueError(f"integrator {self.integrator!r} not in {tuple(_INTEGRATORS)}")
        if self.contacts not in _CONTACTS:
            raise ValueError(f"contacts {self.contacts!r} not in {_CONTACTS}")
        check_solver(self.solver, self.solver_iterations, self.ls_iterations)
        for name in ("frame_skip", "horizon"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be ≥ 1")
        if self.max_contact_points == 0 or self.max_contact_points < -1:
            raise ValueError(f"max_contact_points={self.max_contact_points} must be −1 or ≥ 1")
        if not self.timestep > 0:
            raise ValueError(f"timestep={self.timestep} must be > 0")
        if self.reset_noise < 0:
            raise ValueError(f"reset_noise={self.reset_noise} must be ≥ 0")
        if self.impl not in _IMPLS:
            raise ValueError(f"impl {self.impl!r} not in {_IMPLS}")
        if self.naconmax < 1 or self.njmax < 1:
            raise ValueError(f"naconmax={self.naconmax}, njmax={self.njmax} must be ≥ 1")


# (leg name, hip offset direction (sx, sy), ankle range in degrees); gym's ant.
_LEGS = (
    ("1", (1.0, 1.0), (30, 70)),
    ("2", (-1.0, 1.0), (-70, -30)),
    ("3", (-1.0, -1.0), (-70, -30)),
    ("4", (1.0, -1.0), (30, 70)),
)
_ACTUATED = ("hip_4", "ankle_4", "hip_1", "ankle_1", "hip_2", "ankle_2", "hip_3", "ankle_3")


def ant_maze_xml(config: AntUMazeConfig = AntUMazeConfig()) -> str:
    """The MJCF of the ant U maze for `config` (also loadable by native MuJoCo)."""
    # contype/conaffinity bits: 1 = floor, 2 = walls. Ant geoms carry the contype, world geoms
    # the conaffinity, so ant geoms never pair with each other.
    touch = 'contype="3" conaffinity="0"'
    quiet = touch if config.contacts == "all" else 'contype="0" conaffinity="0"'
    legs = []
    for name, (sx, sy), (lo, hi) in _LEGS:
        ax, ay = (-1, 1) if sx * sy > 0 else (1, 1)  # gym's ankle axes
        legs.append(f"""
      <body name="leg_{name}" pos="0 0 0">
        <geom name="aux_{name}_geom" fromto="0 0 0 {0.2 * sx} {0.2 * sy} 0" {quiet}/>
        <body name="aux_{name}" pos="{0.2 * sx} {0.2 * sy} 0">
          <joint name="hip_{name}" type="hinge" axis="0 0 1" range="-30 30"/>
          <geom name="upper_{name}_geom" fromto="0 0 0 {0.2 * sx} {0.2 * sy} 0" {quiet}/>
          <body name="lower_{name}" pos="{0.2 * sx} {0.2 * sy} 0">
            <joint name="ankle_{name}" type="hinge" axis="{ax} {ay} 0" range="{lo} {hi}"/>
            <geom name="ankle_{name}_geom" fromto="0 0 0 {0.4 * sx} {0.4 * sy} 0" {touch}/>
          </body>
        </body>
      </body>""")
    motors = "\n".join(
        f'    <motor joint="{j}" gear="30" ctrllimited="true" ctrlrange="-1 1"/>' for j in _ACTUATED
    )
    walls = U_LAYOUT.mjx_walls()
    x0, y0, x1, y1 = walls.interior
    h = WALL_HALF_HEIGHT
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    hx, hy = (x1 - x0) / 2, (y1 - y0) / 2
    wall = 'contype="0" conaffinity="2"'
    wall_geoms = []
    for k, ((px, py), (nx, ny)) in enumerate(walls.planes.tolist()):
        # A plane's collision surface is infinite; pos picks the wall line, size is cosmetic.
        pos = (px, cy) if nx != 0 else (cx, py)
        size = (h, hy) if nx != 0 else (hx, h)
        wall_geoms.append(
            f'    <geom name="wall_plane_{k}" type="plane" pos="{pos[0]} {pos[1]} {h}" '
            f'zaxis="{nx} {ny} 0" size="{size[0]} {size[1]} 0.1" {wall}/>'
        )
    for k, (bx0, by0, bx1, by1) in enumerate(walls.boxes.tolist()):
        wall_geoms.append(
            f'    <geom name="wall_box_{k}" type="box" '
            f'pos="{(bx0 + bx1) / 2} {(by0 + by1) / 2} {h}" '
            f'size="{(bx1 - bx0) / 2} {(by1 - by0) / 2} {h}" {wall}/>'
        )
    wall_xml = "\n".join(wall_geoms)
    numeric = ""
    if config.max_contact_points > 0:
        numeric = (
            f'  <custom><numeric name="max_contact_points" '
            f'data="{config.max_contact_points}"/></custom>\n'
        )
    eulerdamp = "enable" if config.eulerdamp else "disable"
    return f"""<mujoco model="ant_u_maze">
  <compiler angle="degree" inertiafromgeom="true"/>
  <option timestep="{config.timestep}" integrator="{_INTEGRATORS[config.integrator]}"
          solver="{config.solver}" iterations="{config.solver_iterations}"
          ls_iterations="{config.ls_iterations}" jacobian="dense">
    <flag eulerdamp="{eulerdamp}"/>
  </option>
{numeric}  <default>
    <joint armature="1" damping="1" limited="true"/>
    <geom type="capsule" size="0.08" condim="3" density="5.0" friction="1 0.5 0.5"
          margin="0.01"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" pos="{cx} {cy} 0" size="{hx + 2} {hy + 2} 0.1"
          contype="0" conaffinity="1"/>
{wall_xml}
    <body name="torso" pos="0 0 0.75">
      <joint name="root" type="free" armature="0" damping="0" limited="false" margin="0.01"/>
      <geom name="torso_geom" type="sphere" size="{TORSO_RADIUS}" {touch}/>{"".join(legs)}
    </body>
  </worldbody>
  <actuator>
{motors}
  </actuator>
</mujoco>
"""


class AntUMaze(OnMaze, GoalEnv):
    """The ant U maze as a `GoalEnv` (module docstring has the model and the choices)."""

    layout: MazeLayout = U_LAYOUT  # the point mazes' U (`OnMaze`: maps, free-space tests)

    def __init__(self, config: AntUMazeConfig = AntUMazeConfig()):
        self.config = config
        self.mj_model = mujoco.MjModel.from_xml_string(ant_maze_xml(config))
        # A local device (MJX's default for either impl in one process): its default,
        # jax.devices()[0], is another process's in a multi-process sweep.
        self.sys = mjx.put_model(self.mj_model, impl=config.impl, device=jax.local_devices()[0])
        mj_data = mujoco.MjData(self.mj_model)
        mujoco.mj_forward(self.mj_model, mj_data)
        pool = dict(naconmax=config.naconmax, njmax=config.njmax) if config.impl == "warp" else {}
        self._data0 = mjx.put_data(self.mj_model, mj_data, impl=config.impl,
                                   device=jax.local_devices()[0], **pool)
        self._qpos0 = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        self.spec = GoalEnvSpec(
            name="AntUMaze",
            obs_size=self.mj_model.nq + self.mj_model.nv,  # 15 + 14
            action_size=self.mj_model.nu,
            goal_size=2,
            horizon=config.horizon,
            success_radius=1.0,
            final_goal=(0.0, 8.0),
            goal_low=(-2.0, -2.0),
            goal_high=(10.0, 10.0),
            action_low=(-1.0,) * self.mj_model.nu,
            action_high=(1.0,) * self.mj_model.nu,
        )

    # ---- physics ------------------------------------------------------------------------------
    def _reset_physics(self, rng: jax.Array) -> tuple[Any, jax.Array, jax.Array]:
        """Random start: qpos0 + U(±noise) [15], qvel ~ N(0, noise²) [14]."""
        k_pos, k_vel = jax.random.split(rng)
        nq, nv = self.mj_model.nq, self.mj_model.nv
        s = self.config.reset_noise
        qpos = self._qpos0 + jax.random.uniform(k_pos, (nq,), jnp.float32, -s, s)
        qvel = s * jax.random.normal(k_vel, (nv,), jnp.float32)
        data = self._data0.replace(
            qpos=qpos,
            qvel=qvel,
            ctrl=jnp.zeros_like(self._data0.ctrl),
            qacc_warmstart=jnp.zeros_like(self._data0.qacc_warmstart),
            time=jnp.zeros_like(self._data0.time),
        )
        return data, self._raw_obs(data), qpos[:2]

    def _step_physics(
        self, pipeline_state: Any, action: jax.Array
    ) -> tuple[Any, jax.Array, jax.Array]:
        """`frame_skip` physics steps under ctrl = action [8]."""
        data = pipeline_state.replace(ctrl=action)
        # MJX relies on implicit rank promotion internally (tests set it to "raise").
        with jax.numpy_rank_promotion("allow"):
            data = jax.lax.fori_loop(
                0, self.config.frame_skip, lambda _, d: mjx.step(self.sys, d), data
            )
        return data, self._raw_obs(data), data.qpos[:2]

    def _raw_obs(self, data: Any) -> jax.Array:
        return jnp.concatenate([data.qpos, data.qvel]).astype(jnp.float32)

    # ---- goal-env contract with the non-finite-physics guard ----------------------------------
    def reset_with_goal(self, rng: jax.Array, goal: jax.Array) -> State:
        """Fresh random start with `goal` [2]; info["rng"] seeds later NaN-recovery starts."""
        k_env, k_next = jax.random.split(rng)
        state = super().reset_with_goal(k_env, goal)
        if jnp.issubdtype(k_next.dtype, jax.dtypes.prng_key):
            k_next = jax.random.key_data(k_next)  # raw uint32 [2], so every info leaf is numeric
        return state.replace(
            metrics={**state.metrics, "nan_physics": jnp.zeros((), jnp.float32)},
            info={**state.info, "rng": k_next},
        )

    def step(self, state: State, action: jax.Array) -> State:
        """One env step (base class), then any env whose qpos/qvel turned non-finite is replaced
        by a fresh start with the same goal and step counter (`metrics["nan_physics"]` += 1)."""
        rng, k_reset = jax.random.split(jax.random.wrap_key_data(state.info["rng"]))
        new = super().step(state, action)
        ps = new.pipeline_state
        bad = ~(jnp.all(jnp.isfinite(ps.qpos)) & jnp.all(jnp.isfinite(ps.qvel)))
        goal = new.info["goal"]
        fresh_ps, fresh_raw, fresh_ag = self._reset_physics(k_reset)
        fresh_success = self.is_success(fresh_ag, goal).astype(jnp.float32)
        fresh = new.replace(
            pipeline_state=fresh_ps,
            obs=self._policy_obs(fresh_raw, fresh_ag, goal),
            reward=fresh_success - 1.0,
            info={**new.info, "achieved_goal": fresh_ag, "success": fresh_success},
        )
        out = select(bad, fresh, new)
        return out.replace(
            metrics={
                **new.metrics,
                "nan_physics": state.metrics["nan_physics"] + bad.astype(jnp.float32),
            },
            info={**out.info, "rng": jax.random.key_data(rng)},
        )


# The reference env's physics (gym ant options, every geom colliding, MuJoCo's default solver).
OFFICIAL = dict(
    integrator="rk4",
    contacts="all",
    max_contact_points=-1,
    solver="Newton",
    solver_iterations=100,
    ls_iterations=50,
    timestep=0.01,
    frame_skip=5,
)
# MuJoCo Warp (`impl="warp"`, optional dependency warp-lang): every active contact (no fixed
# slots) and the reference's 100 / 50 solver iterations, which Warp stops per env at
# convergence; with 4 / 8 its gait drifts from the reference's (module docstring).
WARP = dict(impl="warp", solver_iterations=100, ls_iterations=50)
PRESETS = {"mjx": {}, "official": OFFICIAL, "warp": WARP}


def make(preset: str = "mjx", **overrides: Any) -> AntUMaze:
    """`AntUMaze` with `AntUMazeConfig(**PRESETS[preset], **overrides)`: preset "mjx" (default,
    the fast options above), "official" (the reference physics) or "warp" (the fast options on
    MuJoCo Warp); unknown keys raise ValueError."""
    if preset not in PRESETS:
        raise ValueError(f"AntUMaze: unknown preset {preset!r}; known: {sorted(PRESETS)}")
    known = {f.name for f in dataclasses.fields(AntUMazeConfig)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ValueError(f"AntUMaze: unknown config keys {unknown}; known: {sorted(known)}")
    return AntUMaze(AntUMazeConfig(**{**PRESETS[preset], **overrides}))


register("AntUMaze", make)
