"""The paper's plots for a run directory:  python -m experiments.plot RUN_DIR [RUN_DIR ...]

- success.png: eval/success_rate vs env steps;
- curriculum.png: curriculum goals over time on the maze map (paper Fig. 3);
- heatmaps.png: p_CNML(e=1|s) uncertainty and f_φ(s, final goal) over the maze (paper Fig. 2).

`draw_all` (called at the end of training) also saves the heat-map grids to maps.npz so that
this script can redraw everything from files alone.
"""

from __future__ import annotations

import argparse
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from experiments.records import evaluations, load_records, logged_goals  # noqa: E402


def _grid(low, high, n=64):
    xs = np.linspace(low[0], high[0], n)
    ys = np.linspace(low[1], high[1], n)
    xx, yy = np.meshgrid(xs, ys)
    return xx, yy, np.stack([xx.ravel(), yy.ravel()], -1).astype(np.float32)


def compute_maps(program, state, n: int = 64) -> dict:
    """Grids of p_CNML and f over the first two goal coordinates (others at the final goal)."""
    import jax
    import jax.numpy as jnp

    from outpace_jax import potential

    env = program.env
    base = _free_grid(env, n)
    xx = base["xx"]
    q = np.tile(base["final_goal"], (xx.size, 1))
    q[:, 0], q[:, 1] = xx.ravel(), base["yy"].ravel()
    q = jnp.asarray(q)

    @jax.jit
    def maps(state, q):
        p = program.p_cnml(state, q, jax.random.PRNGKey(0))
        goal = jnp.broadcast_to(env.final_goal, q.shape)
        f = potential.value(state.potential, program.scale_goal(q), program.scale_goal(goal))
        return p, f

    p, f = maps(state, q)
    return {**base, "p": np.asarray(p).reshape(xx.shape), "f": np.asarray(f).reshape(xx.shape)}


def _free_grid(env, n: int) -> dict:
    """An n × n grid over the env's first two goal coordinates, where it is free (walls for the
    mazes, all free on the Sawyer table), its goal bounds and final goal."""
    low, high = np.asarray(env.goal_low), np.asarray(env.goal_high)
    xx, yy, pts = _grid(low, high, n)
    free = np.asarray(env.is_free(pts)) if hasattr(env, "is_free") else np.ones(len(pts), bool)
    return {"xx": xx, "yy": yy, "free": free.reshape(xx.shape),
            "final_goal": np.asarray(env.final_goal), "low": low, "high": high}


def env_map(env_name: str, env_options: tuple[str, ...] = (), n: int = 128) -> dict:
    """`_free_grid` of the named env: the map `compute_maps` draws on, without a trained state,
    for drawing a curriculum from its logs alone."""
    import envs_mjx

    return _free_grid(envs_mjx.make(env_name, **envs_mjx.base.parse_options(env_options)), n)


def _scatter_goals(ax, goals: list[tuple[int, np.ndarray]], **kw):
    """The goals' first two coordinates, coloured by the env steps they were proposed at."""
    steps = np.concatenate([np.full(len(g), s) for s, g in goals])
    pts = np.concatenate([g for _, g in goals])
    return ax.scatter(pts[:, 0], pts[:, 1], c=steps, cmap="viridis", **kw)


def _walls(ax, maps):
    wall = np.ma.masked_where(maps["free"], np.ones_like(maps["xx"]))
    ax.pcolormesh(maps["xx"], maps["yy"], wall, cmap="Greys", vmin=0, vmax=1.5, shading="auto")
    ax.set(xlim=(maps["low"][0], maps["high"][0]), ylim=(maps["low"][1], maps["high"][1]))


def curriculum_panels(goals: dict[str, list[tuple[int, np.ndarray]]], maps: dict, path: str,
                      title: str, every: int = 1) -> None:
    """Paper Fig. 3 for a sweep: one panel per member (name → its `logged_goals`), the training
    goals of every `every`-th logged round on the map, coloured by env steps, with the final
    goal."""
    n = len(goals)
    fig, axes = plt.subplots(1, n, figsize=(3.3 * n + 0.8, 3.6), squeeze=False)
    sc = None
    for ax, (name, member_goals) in zip(axes[0], goals.items(), strict=True):
        _walls(ax, maps)
        if member_goals:
            sc = _scatter_goals(ax, member_goals[::every], s=3, alpha=0.6)
        ax.plot(*maps["final_goal"][:2], "r*", ms=12)
        ax.set(title=name, aspect="equal")
        ax.tick_params(labelsize=7)
    if sc is not None:
        fig.colorbar(sc, ax=list(axes[0]), label="env steps", shrink=0.85)
    fig.suptitle(title, fontsize=10, y=1.04)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def redraw(run_dir: str) -> list[str]:
    """Draw every plot whose inputs exist in run_dir; returns the written paths."""
    records = load_records(run_dir)
    out = []
    evals = [(step, r["eval/success_rate"]) for step, r in evaluations(records)]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    if evals:
        x, y = zip(*evals, strict=True)
        ax.plot(x, y, marker="o")
    ax.set(xlabel="env steps", ylabel="eval success rate", ylim=(-0.05, 1.05),
           title=os.path.basename(os.path.normpath(run_dir)))
    ax.grid(alpha=0.3)
    path = os.path.join(run_dir, "success.png")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    out.append(path)

    maps_path = os.path.join(run_dir, "maps.npz")
    maps = dict(np.load(maps_path)) if os.path.exists(maps_path) else None
    goals = logged_goals(records)
    if goals:
        fig, ax = plt.subplots(figsize=(4.5, 4.5))
        if maps is not None:
            _walls(ax, maps)
            ax.plot(*maps["final_goal"][:2], "r*", ms=14, label="final goal")
        sc = _scatter_goals(ax, goals, s=6)
        fig.colorbar(sc, ax=ax, label="env steps")
        ax.set(title="curriculum goals", aspect="equal")
        path = os.path.join(run_dir, "curriculum.png")
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)
        out.append(path)

    if maps is not None:
        fig, axes = plt.subplots(1, 2, figsize=(9, 4))
        for ax, key, title in ((axes[0], "p", "p_CNML(e=1|s)"),
                               (axes[1], "f", "f_φ(s, final goal)")):
            val = np.ma.masked_where(~maps["free"], maps[key])
            im = ax.pcolormesh(maps["xx"], maps["yy"], val, shading="auto", cmap="viridis")
            fig.colorbar(im, ax=ax)
            ax.plot(*maps["final_goal"][:2], "r*", ms=12)
            ax.set(title=title, aspect="equal")
        path = os.path.join(run_dir, "heatmaps.png")
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)
        out.append(path)
    return out


def draw_all(run_dir: str, program, state) -> list[str]:
    np.savez(os.path.join(run_dir, "maps.npz"), **compute_maps(program, state))
    return redraw(run_dir)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dirs", nargs="+")
    for run_dir in ap.parse_args().run_dirs:
        for path in redraw(run_dir):
            print(path)


if __name__ == "__main__":
    main()
