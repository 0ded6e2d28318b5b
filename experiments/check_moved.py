"""How often a random-action episode moves the achieved goal past the curriculum pool's threshold.

    python -m experiments.check_moved --episodes 200

OUTPACE's curriculum draws candidates only from trajectories with ‖ag_0 − ag_T‖ >
`moved_threshold` (REFERENCE §2; 0.2 Ant, 0.02 Sawyer: `outpace_jax.config.ENV_CONSTANTS`). Until
one such trajectory exists the pool is empty and the goals cannot move, so this script measures,
for each env, the displacement ‖ag_0 − ag_T‖ of N episodes of uniform random actions in the
action box over the env's horizon (the seed-step behaviour) in two scenes:

- ours: the `envs_mjx` env as the trainer runs it (vmapped MJX, default physics options);
- reference: the reference repository's scene in native MuJoCo, rebuilt from its XML assets
  (read from a git clone of it, `--reference-repo`, into a temporary directory; texture files
  are dropped, they only colour the rendering and some are absent from the repository):
  - AntUMaze: envs/AntEnv/envs/antenv/assets/ant.xml (RK4, dt 0.01, frame skip 5) plus the
    AntMazeSmall-v0 walls as its maze_env.py builds them (one box of half-size (2, 2, 1) per
    wall cell at (4j − 4, 4i − 4, 1), contype = conaffinity = 1); reset qpos0 + U(±0.1),
    qvel ~ N(0, 0.1²); achieved goal = torso xy.
  - Sawyer: envs/metaworld_assets/sawyer_xyz/sawyer_peg_push.xml / sawyer_peg_pick_and_place.xml
    with metaworld's SawyerXYZEnv control: weld relpose reset to identity at construction; reset
    = mj_resetData, 50 × (mocap at (0.4, 0.8, 0.2), quat (1, 0, 1, 0), fingers ctrl (−1, 1),
    5 physics steps), then the peg's free joint at (0.4, 0.8, 0.02) + U(±0.05) in x, y with zero
    velocity; step = mocap += 0.01·a[:3] clipped to (−0.5, 0.2, 0.05)…(0.5, 1, 0.5), fingers
    ctrl (a3, −a3), 5 physics steps; achieved goal = site pegHead. The hand reset does not
    depend on anything random, so it is simulated once and its state copied into every episode.
"""

from __future__ import annotations

import argparse
import pathlib
import posixpath
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from scipy.stats import binomtest

import envs_mjx
from experiments.benchutil import write_csv
from outpace_jax.config import ENV_CONSTANTS

ENVS = ("AntUMaze", "SawyerPegPush", "SawyerPegPickPlace")
QUANTILES = (0.1, 0.25, 0.5, 0.75, 0.9, 0.95, 0.99)

# The reference's AntMazeSmall-v0 structure (maze_env_utils.construct_maze), row i at y = 4i − 4.
ANT_MAZE_ROWS = ("11111", "1r001", "11101", "1g001", "11111")
SAWYER_XML = {"SawyerPegPush": "sawyer_peg_push.xml",
              "SawyerPegPickPlace": "sawyer_peg_pick_and_place.xml"}
HAND_INIT = (0.4, 0.8, 0.2)
PEG_INIT = (0.4, 0.8, 0.02)
HAND_LOW, HAND_HIGH = (-0.5, 0.2, 0.05), (0.5, 1.0, 0.5)
MOCAP_QUAT = (1.0, 0.0, 1.0, 0.0)


def git_show(repo: str, path: str) -> bytes:
    return subprocess.run(["git", "-C", repo, "show", f"HEAD:{path}"], capture_output=True,
                          check=True).stdout


def export_model(repo: str, path: str, root: pathlib.Path) -> pathlib.Path:
    """Write the reference model `path` and every file it includes or loads as a mesh under
    `root` (MuJoCo resolves them all relative to the main file's directory), textures dropped.
    Returns the main file's path."""
    main_dir = posixpath.dirname(path)
    todo, seen = [path], set()
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        dst = root / p
        dst.parent.mkdir(parents=True, exist_ok=True)
        data = git_show(repo, p)
        if not p.endswith(".xml"):
            dst.write_bytes(data)
            continue
        tree = ET.ElementTree(ET.fromstring(data))
        for parent in tree.iter():
            for el in list(parent):
                if el.tag == "texture" and "file" in el.attrib:
                    parent.remove(el)
                elif el.tag == "material":
                    el.attrib.pop("texture", None)
                elif el.tag in ("include", "mesh") and "file" in el.attrib:
                    todo.append(posixpath.normpath(posixpath.join(main_dir, el.get("file"))))
        tree.write(dst)
    return root / path


def ours(name: str, episodes: int, seed: int, batch: int) -> np.ndarray:
    """‖ag_0 − ag_T‖ [episodes] of random-action episodes in our MJX env, `batch` envs per call:
    on a 2-core CPU a 1000-env batch of the Ant hung at 0% CPU (jaxlib's batched LAPACK kernels,
    here MJX's Newton Cholesky, block XLA's intra-op pool threads; see outpace_jax/networks.py)."""
    env = envs_mjx.make(name)

    @jax.jit
    def run(key: jax.Array) -> jax.Array:
        start, final, _ = envs_mjx.random_rollout(env, key, batch, env.horizon)
        return jnp.linalg.norm(final.info["achieved_goal"] - start.info["achieved_goal"], axis=-1)

    keys = jax.random.split(jax.random.key(seed), -(-episodes // batch))
    return np.concatenate([np.asarray(run(k)) for k in keys])[:episodes]


def reference_ant(repo: str, episodes: int, seed: int, horizon: int) -> np.ndarray:
    root = ET.fromstring(git_show(repo, "envs/AntEnv/envs/antenv/assets/ant.xml"))
    world = root.find("worldbody")
    for i, row in enumerate(ANT_MAZE_ROWS):
        for j, cell in enumerate(row):
            if cell == "1":
                ET.SubElement(world, "geom", name=f"block_{i}_{j}", type="box", size="2 2 1",
                              pos=f"{4 * j - 4} {4 * i - 4} 1", contype="1", conaffinity="1")
    m = mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    out = np.empty(episodes)
    for e in range(episodes):
        mujoco.mj_resetData(m, d)
        d.qpos[:] = m.qpos0 + rng.uniform(-0.1, 0.1, m.nq)
        d.qvel[:] = 0.1 * rng.standard_normal(m.nv)
        mujoco.mj_forward(m, d)
        start = d.qpos[:2].copy()
        for _ in range(horizon):
            d.ctrl[:] = rng.uniform(-1.0, 1.0, m.nu)
            for _ in range(5):
                mujoco.mj_step(m, d)
        out[e] = np.linalg.norm(d.qpos[:2] - start)
    return out


def reference_sawyer(repo: str, name: str, episodes: int, seed: int, horizon: int) -> np.ndarray:
    with tempfile.TemporaryDirectory() as tmp:
        path = export_model(repo, f"envs/metaworld_assets/sawyer_xyz/{SAWYER_XML[name]}",
                            pathlib.Path(tmp))
        m = mujoco.MjModel.from_xml_path(str(path))
    for i in np.nonzero(m.eq_type == int(mujoco.mjtEq.mjEQ_WELD))[0]:
        m.eq_data[i, 3:10] = (0, 0, 0, 1, 0, 0, 0)  # relpose, after the anchor (mujoco ≥ 2.2)
    peg = m.jnt_qposadr[m.body("peg").jntadr[0]]
    peg_dof = m.jnt_dofadr[m.body("peg").jntadr[0]]
    head = m.site("pegHead").id
    d = mujoco.MjData(m)

    def control(a: np.ndarray) -> None:
        d.mocap_pos[0] = np.clip(d.mocap_pos[0] + 0.01 * np.clip(a[:3], -1, 1), HAND_LOW,
                                 HAND_HIGH)
        d.mocap_quat[0] = MOCAP_QUAT
        d.ctrl[:] = (a[3], -a[3])
        for _ in range(5):
            mujoco.mj_step(m, d)

    mujoco.mj_resetData(m, d)
    for _ in range(50):
        d.mocap_pos[0] = HAND_INIT
        control(np.array([0.0, 0.0, 0.0, -1.0]))
    reset = mujoco.MjData(m)
    mujoco.mj_copyData(reset, m, d)
    rng = np.random.default_rng(seed)
    out = np.empty(episodes)
    for e in range(episodes):
        mujoco.mj_copyData(d, m, reset)
        d.qpos[peg:peg + 3] = np.asarray(PEG_INIT) + np.r_[rng.uniform(-0.05, 0.05, 2), 0.0]
        d.qvel[peg_dof:peg_dof + 6] = 0.0
        mujoco.mj_forward(m, d)
        start = d.site_xpos[head].copy()
        for _ in range(horizon):
            control(rng.uniform(-1.0, 1.0, 4))
        out[e] = np.linalg.norm(d.site_xpos[head] - start)
    return out


def summarize(env: str, scene: str, disp: np.ndarray, threshold: float) -> dict:
    q = np.quantile(disp, QUANTILES)
    k = int(np.sum(disp > threshold))
    ci = binomtest(k, disp.size).proportion_ci(0.95, method="wilson")
    return {"env": env, "scene": scene, "episodes": disp.size, "threshold": threshold,
            "moved": k / disp.size, "moved_ci95": f"[{ci.low:.3f}, {ci.high:.3f}]",
            **{f"q{int(100 * p)}": float(v) for p, v in zip(QUANTILES, q, strict=True)},
            "max": float(disp.max())}


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--envs", default=",".join(ENVS), help=f"comma-separated, among {ENVS}")
    p.add_argument("--episodes", type=int, default=200, help="random-action episodes per scene")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=50, help="our env: episodes per MJX call")
    p.add_argument("--reference-repo", default=None,
                   help="a git clone of the reference implementation (github.com/jayLEE0301/"
                        "outpace_official); without it only our scenes are measured")
    p.add_argument("--csv", default="build/check_moved.csv", help="CSV output path")
    args = p.parse_args(argv)
    names = [n.strip() for n in args.envs.split(",") if n.strip()]
    if any(n not in ENVS for n in names) or min(args.episodes, args.batch) < 1:
        p.error(f"--envs must be among {', '.join(ENVS)}; --episodes and --batch ≥ 1")

    cols = ["env", "scene", "episodes", "threshold", "moved", "moved_ci95",
            *(f"q{int(100 * q)}" for q in QUANTILES), "max"]
    print("| " + " | ".join(cols) + " |\n|" + "---|" * len(cols), flush=True)
    rows = []
    for name in names:
        horizon = envs_mjx.make(name).horizon  # the reference's too (REFERENCE §1)
        threshold = ENV_CONSTANTS[name].moved_threshold
        scenes = {"ours (MJX)": lambda: ours(name, args.episodes, args.seed, args.batch)}
        if args.reference_repo is not None:
            scenes["reference (native MuJoCo)"] = lambda: (
                reference_ant(args.reference_repo, args.episodes, args.seed, horizon)
                if name == "AntUMaze" else
                reference_sawyer(args.reference_repo, name, args.episodes, args.seed, horizon))
        for scene, measure in scenes.items():
            row = summarize(name, scene, measure(), threshold)
            rows.append(row)
            cells = [f"{v:.4f}" if isinstance(v, float) else str(v) for v in row.values()]
            print("| " + " | ".join(cells) + " |", flush=True)
    write_csv(args.csv, rows)
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
