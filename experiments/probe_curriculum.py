"""Where OUTPACE's curriculum stands near the final goal, from a sweep's last checkpoint:
    python -m experiments.probe_curriculum SWEEP_DIR [--member 0] [--seed 0]

Prints, for one member of a one-setting sweep: how close the pool's candidate states come to
the final goal and p_CNML(e=1|s) on them by distance band; the proposed goals' distances; and
the proposal recomputed from the same state (same p_CNML draw) without and with
`cost_v_cap`, by the temporal-distance term alone, and both in the other cost form, so that a
curriculum that stalls next to the final goal can be told apart: no candidate there (the pool
has not got there), or candidates there that the cost ranks below others (p_CNML saturated,
the temporal-distance term deciding).

On a maze, `--path` prints the same by position along the corridor from the start to the final
goal (a stall far from the final goal, e.g. at a corner of the Spiral, shows there and not in
the distance bands): candidates, p_CNML and the main buffer's achieved goals per 4 units of
path, p_CNML and the temporal distance from the start (both cost forms') on the corridor's
centre line, and the goals' path positions (proposed, and re-proposed as above).
`--cnml-hidden 512 512` (or
`--cnml-outer-points 1023`) first retrains meta-NML from a fresh initialisation at that width
(outer set) on the state's own data (as many epochs as the run had made, or `--cnml-epochs`),
to tell a trait of the classifier's settings from one of the data; `--balanced-negatives 1.0`
retrains it with its negatives drawn equally often from every visited 1 × 1 cell of the goal
space instead of uniformly over the main buffer (a pile-up of visits then no longer lowers p).
`--history 25000` prints only, per window of that many env steps, where the rounds' curriculum
goals stood along the corridor, so that a curriculum that advances and falls back shows as
such, with the proposals' own account where the run logged it (the matched states' p_CNML,
the best candidate's, and the pool's nearest approach to the final goal), the largest
fall-back and the share of goals in the goal box's corner pockets (`--until N`: over the first
N env steps only); it reads the member's
metrics.jsonl and config.json alone (no checkpoint needed, so it also works on a running
sweep), or the <member>.history.jsonl.gz and config.json of a folder that `experiments.report`
wrote (RUN_DIR such a folder, e.g. docs/results/AntUMaze/…).
`--rewards` prints instead where SAC's positive rewards come from: on main-buffer rows drawn as
SAC draws them (HER-relabelled), per goal position along the corridor, f_φ on (s′, g) and on
(g, g), the positive fraction and how many of those goals lie inside B_f's own goal range, and
for the positive rows their age against B_f's window; with `--step N` from the checkpoint at N
env steps (any mode; default the latest), so that a run's checkpoints can be compared.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import itertools
import os
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

import envs_mjx
from envs_mjx.maze_layout import MazeLayout
from experiments.records import CURRICULUM_DIAGNOSTICS, HISTORY_SUFFIX, load_jsonl, load_records
from experiments.report import member_dirs
from experiments.sweep import init_members
from outpace_jax import checkpoint, cnml, curriculum, potential, replay
from outpace_jax import sweep as sw
from outpace_jax.config import TrainConfig
from outpace_jax.trainer import Program, TrainState, make_env

BANDS = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 5.0, np.inf)
PATH_BIN = 4.0  # one maze cell


def corridor(layout: MazeLayout, goal: np.ndarray) -> np.ndarray:
    """The corridor's centre line from the start to `goal` [2]: the start, the centres of the
    cells of the shortest cell path between them (breadth-first over free cells), and `goal`
    → [P, 2]."""
    start, end = layout.start_cell, tuple(int(v) for v in layout.world_to_cell(goal))
    prev, todo = {start: None}, [start]
    for cell in todo:  # each free cell enters once, so this ends
        if cell == end:
            break
        i, j = cell
        for nb in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
            if nb not in prev and not layout.is_wall_cell(*nb):
                prev[nb] = cell
                todo.append(nb)
    if end not in prev:
        raise SystemExit(f"no free path from the start to the final goal {goal.tolist()}")
    cells = [end]
    while prev[cells[-1]] is not None:
        cells.append(prev[cells[-1]])
    pts = [layout.cell_centre(*c) for c in reversed(cells)]
    return np.asarray(pts[:-1] + [tuple(goal)], np.float64)


def path_position(line: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Arc length along the polyline line [P, 2] of the nearest point to each xy [N, 2] → [N]."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    best, pos, start = np.full(len(xy), np.inf), np.zeros(len(xy)), 0.0
    for a, b in zip(line[:-1], line[1:], strict=True):
        length = np.linalg.norm(b - a)
        t = np.clip((xy - a) @ (b - a) / length**2, 0.0, 1.0)
        d = np.linalg.norm(xy - (a + t[:, None] * (b - a)), axis=1)
        near = d < best
        best[near], pos[near] = d[near], start + t[near] * length
        start += length
    return pos


def cell_balanced_logits(ag: np.ndarray, size: int, cell: float) -> np.ndarray:
    """Log-probabilities [N] over the buffer's N slots that draw each of its first `size`
    achieved goals ag [N, G] with probability ∝ 1 / (goals in its cell): square cells of side
    `cell` over the first two coordinates, so that every visited cell is drawn equally often
    however many goals piled up in it; −inf for the empty slots."""
    ids = np.floor(np.asarray(ag, np.float64)[:size, :2] / cell).astype(np.int64)
    _, inv, counts = np.unique(ids, axis=0, return_inverse=True, return_counts=True)
    weights = np.zeros(len(ag))
    weights[:size] = 1.0 / counts[inv.ravel()]
    with np.errstate(divide="ignore"):
        return np.log(weights / weights.sum())


class BalancedNegatives(Program):
    """A program whose meta-NML negatives are drawn by fixed log-probabilities over the main
    buffer's slots (`cell_balanced_logits` of one saved state) instead of uniformly."""

    def __init__(self, config: TrainConfig, logits: np.ndarray):
        super().__init__(config)
        self.neg_logits = jnp.asarray(logits, jnp.float32)

    def cnml_negatives(self, state: TrainState, rng: jax.Array, n: int) -> jax.Array:
        return state.main.ag[jax.random.categorical(rng, self.neg_logits, shape=(n,))]


def retrain_cnml(prog: Program, st: TrainState, epochs: int) -> TrainState:
    """st with prog's classifier (its config's meta-NML fields, e.g. cnml_hidden, and its
    negatives) freshly initialised and meta-trained `epochs` epochs on st's data (G+ and the
    main buffer)."""
    fresh = cnml.init(jax.random.PRNGKey(0), prog.cnml_config, prog.G)
    st = st.replace(cnml=fresh.replace(meta_lr=st.cnml.meta_lr), rng=jax.random.PRNGKey(1))
    epoch = jax.jit(lambda s: prog.cnml_train(s, 1))
    for _ in range(epochs):
        st, m = epoch(st)
    print(f"meta-NML retrained {epochs} epochs: meta loss {float(m['cnml/meta_loss']):.4f}")
    return st


def maze_corridor(env: envs_mjx.GoalEnv, name: str, option: str) -> np.ndarray:
    """The corridor from the start to the final goal of the env's maze; `name` (the env's) and
    `option` (the flag) go into the error for an env without a layout."""
    layout = getattr(env, "layout", None)
    if layout is None:
        raise SystemExit(f"{option} needs a maze env; {name} has no layout")
    return corridor(layout, np.asarray(env.final_goal, np.float64))


def valid_candidates(program: Program, st: TrainState) -> np.ndarray:
    """The candidate states [N, G] of the pool's valid (moved) trajectories, as the curriculum
    takes them (`curriculum.candidate_states`)."""
    cand = np.asarray(curriculum.candidate_states(st.pool, program.candidate_stride))
    return cand[np.asarray(st.pool.valid)].reshape(-1, cand.shape[-1])


def print_path(program: Program, st: TrainState, cand: np.ndarray, p: np.ndarray,
               key: jax.Array, reproposed: dict[str, np.ndarray]) -> None:
    """The curriculum by position along the corridor to the final goal (see the module doc)."""
    line = maze_corridor(program.env, program.config.env, "--path")
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    total = float(cum[-1])
    at = path_position(line, cand)
    size = int(st.main.size)
    buf = path_position(line, np.asarray(st.main.ag)[:size])
    print(f"path from the start to the final goal: {total:.0f} units")
    print("| path position | candidates | mean p | max p | main-buffer achieved goals |\n"
          "|---|---|---|---|---|")
    for lo in np.arange(0.0, total, PATH_BIN):
        m = (at >= lo) & (at < lo + PATH_BIN)
        n_buf = int(np.sum((buf >= lo) & (buf < lo + PATH_BIN)))
        if m.any() or n_buf:
            row = f"{m.sum()} | {p[m].mean():.3f} | {p[m].max():.3f}" if m.any() else "0 | | "
            print(f"| {lo:.0f}–{lo + PATH_BIN:.0f} | {row} | {n_buf} |")
    s = np.arange(0.0, total + 1e-9, PATH_BIN / 2)
    pts = np.stack([np.interp(s, cum, line[:, 0]), np.interp(s, cum, line[:, 1])], axis=1)
    pts = jnp.asarray(pts, jnp.float32)
    p_line = np.asarray(program.p_cnml(st, pts, key))
    # the temporal distance from the start: the official cost's −f(ag₀ = start, s), unscaled,
    # and the paper's, anchored at f(s, s) (TrainConfig.cost_form)
    v_line, v_anchored = (np.asarray(v) for v in potential.temporal_distance(
        st.potential, program.scale_goal(jnp.broadcast_to(pts[0], pts.shape)),
        program.scale_goal(pts)))
    print("on the centre line (position: p, −f(start, s), −f(start, s) + f(s, s)): "
          + " ".join(f"{a:.0f}: {q:.2f}, {v:.2f}, {w:.2f}"
                     for a, q, v, w in zip(s, p_line, v_line, v_anchored, strict=True)))
    for name, goals in {"state": st.goals, **reproposed}.items():
        print(f"goals' path positions, {name}:",
              " ".join(f"{a:.1f}" for a in np.sort(path_position(line, goals))))


def reward_sources(program: Program, st: TrainState, key: jax.Array, n: int) -> dict:
    """n main-buffer rows drawn as SAC draws its main part (HER-relabelled) → per row [n]:
    reward, f(s′, g), f(g, g), age (transitions since the row was stored), relabelled, and
    [n, G] next_ag and goal (raw); and [m, G] goals of m B_f rows drawn the same way (f_φ's
    own training goals)."""
    cfg, r = program.config, program.env.success_radius
    s = replay.sample(st.main, key, n, future_p=cfg.future_p, success_radius=r)
    b = replay.sample(st.bf, jax.random.fold_in(key, 1), min(n, 50_000), future_p=cfg.future_p,
                      success_radius=r)
    goal = program.scale_goal(s.goal)
    return {
        "reward": np.asarray(program.rewards(st, s.success, s.next_ag, s.goal)),
        "f_next": np.asarray(potential.value(st.potential, program.scale_goal(s.next_ag), goal)),
        "f_goal": np.asarray(potential.value(st.potential, goal, goal)),
        "age": np.asarray((st.main.ptr - s.index) % st.main.capacity),
        "relabelled": np.asarray(s.relabelled),
        "next_ag": np.asarray(s.next_ag), "goal": np.asarray(s.goal),
        "bf_goal": np.asarray(b.goal),
    }


def print_rewards(program: Program, st: TrainState, key: jax.Array, n: int = 200_000) -> None:
    """Where SAC's positive rewards come from, by goal position along the corridor."""
    line = maze_corridor(program.env, program.config.env, "--rewards")
    src = reward_sources(program, st, key, n)
    at, bf_at = path_position(line, src["goal"]), path_position(line, src["bf_goal"])
    lo_bf, hi_bf = np.quantile(bf_at, [0.01, 0.99])
    pos = src["reward"] > 0
    print(f"f_φ's reward reference (stat_max) {float(st.potential.stat_max):.2f}, std "
          f"{float(st.potential.stat_std):.2f}; B_f holds the last {int(st.bf.size):,} "
          f"transitions, its goals at path positions {lo_bf:.1f}–{hi_bf:.1f} (1–99%)")
    print(f"{n:,} main-buffer rows: {pos.mean():.2%} positive (relabelled "
          f"{pos[src['relabelled']].mean():.2%}, stored {pos[~src['relabelled']].mean():.2%}), "
          f"reward max {src['reward'].max():.2f}")
    print("| goal path position | rows | mean f(s′, g) | mean f(g, g) | positive | goals inside "
          "B_f's range |\n|---|---|---|---|---|---|")
    for lo in np.arange(0.0, float(at.max()) + PATH_BIN, PATH_BIN):
        m = (at >= lo) & (at < lo + PATH_BIN)
        if m.any():
            inside = np.mean((at[m] >= lo_bf) & (at[m] <= hi_bf))
            print(f"| {lo:.0f}–{lo + PATH_BIN:.0f} | {m.sum()} | {src['f_next'][m].mean():.2f} | "
                  f"{src['f_goal'][m].mean():.2f} | {pos[m].mean():.2%} | {inside:.0%} |")
    if pos.any():
        def q(x, fmt):  # min / median / max
            return " / ".join(format(v, fmt) for v in np.quantile(x, [0.0, 0.5, 1.0]))

        print(f"positive rows (min / median / max): age {q(src['age'][pos], ',.0f')} "
              f"transitions; f(s′, g) − f(g, g) {q((src['f_next'] - src['f_goal'])[pos], '.2f')}")


# How near 0.5 the pool's best p counts as a tie: −log p then differs by ≤ 0.04 across the
# tied states, and the reference's cost leaves the choice to its temporal-distance term.
TIE_MARGIN = 0.02
BEST_P = "curriculum/candidate_p_max"


def tied(p_best: np.ndarray) -> np.ndarray:
    """Whether each proposal's best candidate p [N] is within `TIE_MARGIN` of 0.5."""
    return np.abs(np.asarray(p_best, np.float64) - 0.5) <= TIE_MARGIN


def goal_history(line: np.ndarray, records: list[dict], window: int) -> list[dict]:
    """Per window of `window` env steps of a member's log records (those with `goals` [K, 2]
    and those with `eval/success_rate`): the rounds' count, the median and the max over the
    window of each round's median goal path position on `line`, the farthest goal and the best
    eval success (nan where the window has no evaluation); the median over the window's
    proposals of each of `CURRICULUM_DIAGNOSTICS` (keyed by its name after the slash), and
    "tied", the share of them whose best candidate ties at p = 0.5 (`tied`); nan where none
    logged it."""
    bins: dict[int, list[np.ndarray]] = {}
    best: dict[int, float] = {}
    diag: dict[tuple[int, str], list[float]] = {}
    for rec in records:
        w = int(rec["env_steps"]) // window
        if "goals" in rec:
            bins.setdefault(w, []).append(path_position(line, np.asarray(rec["goals"])))
        if "eval/success_rate" in rec:
            best[w] = max(best.get(w, 0.0), float(rec["eval/success_rate"]))
        for k in CURRICULUM_DIAGNOSTICS:
            if k in rec:
                diag.setdefault((w, k), []).append(float(rec[k]))
    rows = []
    for w in sorted(bins):
        pos = np.stack(bins[w])  # [rounds, K]
        med = np.median(pos, axis=1)
        rows.append({"from": w * window, "to": (w + 1) * window, "rounds": len(pos),
                     "median": float(np.median(med)), "max": float(med.max()),
                     "farthest": float(pos.max()), "eval": best.get(w, float("nan")),
                     **{k.split("/")[1]: float(np.median(diag[w, k])) if (w, k) in diag
                        else float("nan") for k in CURRICULUM_DIAGNOSTICS},
                     "tied": float(np.mean(tied(diag[w, BEST_P]))) if (w, BEST_P) in diag
                     else float("nan")})
    return rows


FALL_BACK_ROUNDS = 5  # rounds averaged before a drop counts: one round's outlier is no fall-back


def fall_back(steps: np.ndarray, position: np.ndarray,
              rounds: int = FALL_BACK_ROUNDS) -> dict[str, float]:
    """How far a curriculum fell back along the corridor: from the rounds' env steps [R] and
    median goal path positions [R] (in order), the mean of each `rounds` consecutive rounds,
    and its largest drop below the running maximum of those means ("drop", at the env steps
    "at" of the window's last round), with the last window's mean ("end"). nan where there
    are fewer than `rounds` rounds."""
    if len(position) < rounds:
        return {"drop": float("nan"), "at": float("nan"), "end": float("nan")}
    mean = np.convolve(position, np.ones(rounds) / rounds, mode="valid")
    drop = np.maximum.accumulate(mean) - mean
    i = int(np.argmax(drop))
    return {"drop": float(drop[i]), "at": float(steps[rounds - 1 + i]), "end": float(mean[-1])}


CORNER_MARGIN = 1.5  # how near a corner of the goal box a goal counts as in its pocket


def corner_shares(goals: np.ndarray, low: np.ndarray, high: np.ndarray,
                  margin: float = CORNER_MARGIN) -> dict[tuple[float, ...], float]:
    """Per corner of the box [low, high] (keyed by its coordinates, every combination of low
    and high), the share of goals [N, G] within `margin` of it in every coordinate: a maze's
    outer corner pockets (nan for no goals)."""
    out = {}
    for corner in itertools.product(*zip(np.asarray(low), np.asarray(high), strict=True)):
        near = np.all(np.abs(goals - np.asarray(corner)) <= margin, axis=1)
        out[tuple(float(x) for x in corner)] = float(np.mean(near)) if len(goals) else float("nan")
    return out


def history_source(run_dir: str, member: int) -> tuple[TrainConfig, list[dict]]:
    """The config and the log records of member `member` of a sweep directory (its members'
    metrics.jsonl and config.json), or of a folder that `experiments.report` wrote (its
    <member>.history.jsonl.gz files and config.json)."""
    logs = member_dirs(run_dir)  # a sweep: one directory per member
    names = logs or sorted(f for f in os.listdir(run_dir) if f.endswith(HISTORY_SUFFIX))
    if not 0 <= member < len(names):
        raise SystemExit(f"--member {member}: {run_dir!r} holds {len(names)} member logs")
    config_dir = os.path.join(run_dir, names[member]) if logs else run_dir
    try:  # a sweep member's config.json is a run's config (its setting is in hparams.json)
        config = checkpoint.load_config(config_dir)
    except checkpoint.CheckpointError as e:
        raise SystemExit(str(e)) from e
    if logs:
        return config, load_records(config_dir)
    return config, load_jsonl(os.path.join(run_dir, names[member]))


def print_history(run_dir: str, member: int, window: int, until: int | None = None) -> None:
    """The curriculum goals' path positions per `window` env steps, from the member's log and
    config alone (`history_source`), its largest fall-back (`fall_back`) and the goals' share
    per corner pocket (`corner_shares`); only the rounds up to `until` env steps where given
    (to set runs of different lengths side by side)."""
    config, records = history_source(run_dir, member)
    env = make_env(config)
    line = maze_corridor(env, config.env, "--history")
    records = [r for r in records if until is None or int(r["env_steps"]) <= until]
    rows = goal_history(line, records, window)
    total = float(np.sum(np.linalg.norm(np.diff(line, axis=0), axis=1)))
    names = [k.split("/")[1] for k in CURRICULUM_DIAGNOSTICS] + ["tied"]
    extra = [n for n in names if any(np.isfinite(r[n]) for r in rows)]  # logged by the run
    print(f"curriculum goals' path positions (of {total:.0f}) per window: the rounds' median "
          "goal (its median and max over the window), the farthest goal, best eval success"
          + (f"; the proposals' median {', '.join(n for n in extra if n != 'tied')}"
             if extra else "")
          + (f"; tied: the share of proposals whose best candidate's p is within {TIE_MARGIN} "
             "of 0.5" if "tied" in extra else ""))
    print("| env steps | rounds | median goal: median | median goal: max | farthest goal |"
          " best eval success |" + "".join(f" {n} |" for n in extra)
          + "\n|---|---|---|---|---|---|" + "---|" * len(extra))
    for r in rows:
        print(f"| {r['from']:,}–{r['to']:,} | {r['rounds']} | {r['median']:.1f} | "
              f"{r['max']:.1f} | {r['farthest']:.1f} | {r['eval']:.1f} |"
              + "".join(f" {r[n]:.3g} |" for n in extra))
    # After the first window (the pool's start, where every candidate is new): the ties, and
    # the p of the matched goals and of the pool's worst candidate.
    later = [r for r in records if BEST_P in r and int(r["env_steps"]) >= window]
    if later:
        ties = tied([r[BEST_P] for r in later])
        medians = "".join(
            f"; median {k.split('/')[1]} {np.median([r[k] for r in later if k in r]):.3g}"
            for k in ("curriculum/goal_p", "curriculum/candidate_p_min")
            if any(k in r for r in later))
        print(f"proposals from {window:,} env steps on: {len(later)}; best candidate's p within "
              f"{TIE_MARGIN} of 0.5 in {int(np.sum(ties))} ({np.mean(ties):.2f})" + medians)
    rounds = [r for r in records if "goals" in r]
    fb = fall_back(np.array([int(r["env_steps"]) for r in rounds]),
                   np.array([np.median(path_position(line, np.asarray(r["goals"])))
                             for r in rounds]))
    print(f"largest fall-back (drop of the {FALL_BACK_ROUNDS}-round mean of the rounds' median "
          f"goal below its running maximum): {fb['drop']:.1f} at {fb['at']:,.0f} env steps; "
          f"the last {FALL_BACK_ROUNDS} rounds' mean: {fb['end']:.1f}")
    goals = (np.concatenate([np.asarray(r["goals"]) for r in rounds]) if rounds
             else np.zeros((0, len(env.goal_low))))
    shares = corner_shares(goals, np.asarray(env.goal_low), np.asarray(env.goal_high))
    print(f"of the {len(goals):,} goals, within {CORNER_MARGIN} of each corner of the goal box "
          "(the maze's outer corner pockets): " + ", ".join(
              f"({', '.join(f'{x:g}' for x in c)}) {v:.0%}" for c, v in shares.items()))


def restore_member(run_dir: str, member: int,
                   step: int | None = None) -> tuple[Program, TrainState]:
    """The member's TrainState from the sweep's checkpoint at `step` env steps (None: the
    latest; seeds of one setting)."""
    meta = checkpoint.latest_meta(run_dir)
    if meta is None:
        raise SystemExit(f"no checkpoint under {run_dir!r}")
    program = Program(checkpoint.config_from_dict(meta["config"]))
    mems = sw.members(meta["members"], [{}], 1, first_seed=program.config.seed,
                      pad_to=meta["members"])
    if not 0 <= member < len(mems):
        raise SystemExit(f"--member {member}: the sweep has members 0..{len(mems) - 1}")
    _, state = init_members(program, mems, sw.member_sharding(len(mems)))
    state, _ = checkpoint.restore(run_dir, state, step=step)
    return program, jax.tree.map(lambda x: x[member], state)


def proposals(program: Program, st: TrainState,
              make: Callable[[TrainConfig], Program] = Program) -> dict[str, np.ndarray]:
    """The goals [K, G] the curriculum proposes from st without and with the cap, by the
    temporal-distance term alone, and both again in the other cost form (paper ↔ official:
    what Eq. 11 or the reference's cost would pick from the same pool; the same state, hence
    the same p_CNML draw); `make` builds each variant's program from its config (the probe's
    own program class, so that its negatives stay what they were)."""
    other = "paper" if program.config.cost_form == "official" else "official"
    out = {}
    for name, change in (("no cap", {"cost_v_cap": False}), ("cap", {"cost_v_cap": True}),
                         ("f term only", {"cost": "only_f"}),
                         (f"{other} form", {"cost_form": other, "cost_v_cap": False}),
                         (f"{other} form, f term only", {"cost_form": other, "cost": "only_f"})):
        prog = make(dataclasses.replace(program.config, **change))
        out[name] = np.asarray(prog.propose(st)[0].goals)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--member", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0, help="key of the p_CNML draw on the pool")
    ap.add_argument("--path", action="store_true",
                    help="also by position along the maze corridor to the final goal")
    ap.add_argument("--cnml-hidden", type=int, nargs="+", default=None,
                    help="retrain meta-NML from scratch at this width first")
    ap.add_argument("--cnml-outer-points", type=int, default=None,
                    help="retrain meta-NML from scratch with this outer set per class first")
    ap.add_argument("--balanced-negatives", type=float, default=None, metavar="CELL",
                    help="retrain meta-NML from scratch with negatives drawn ∝ 1 / (visits of "
                    "their CELL × CELL goal-space cell) first")
    ap.add_argument("--cnml-epochs", type=int, default=None,
                    help="epochs of that retraining (default: as many as the run had made)")
    ap.add_argument("--history", type=int, default=None, metavar="ENV_STEPS",
                    help="only the goals' path positions per window of this many env steps, "
                    "from the member's log (no checkpoint needed)")
    ap.add_argument("--until", type=int, default=None, metavar="ENV_STEPS",
                    help="with --history: only the rounds up to this many env steps")
    ap.add_argument("--rewards", action="store_true",
                    help="only where SAC's positive rewards come from (see the module doc)")
    ap.add_argument("--step", type=int, default=None,
                    help="the checkpoint at this many env steps (default: the latest)")
    args = ap.parse_args()
    if args.history is not None and args.history < 1:
        raise SystemExit(f"--history {args.history}: must be ≥ 1")
    if args.until is not None and (args.history is None or args.until < 1):
        raise SystemExit(f"--until {args.until}: needs --history and must be ≥ 1")
    if args.balanced_negatives is not None and not args.balanced_negatives > 0:
        raise SystemExit(f"--balanced-negatives {args.balanced_negatives}: must be > 0")
    if args.cnml_epochs is not None and args.cnml_epochs < 1:
        raise SystemExit(f"--cnml-epochs {args.cnml_epochs}: must be ≥ 1")
    # the two modes of their own print only their own table: a flag of the others is refused
    # rather than silently ignored
    others = {"--path": args.path, "--cnml-hidden": args.cnml_hidden,
              "--cnml-outer-points": args.cnml_outer_points,
              "--balanced-negatives": args.balanced_negatives, "--cnml-epochs": args.cnml_epochs}
    for mode, on, extra in (("--history", args.history is not None, {"--step": args.step}),
                            ("--rewards", args.rewards, {"--history": args.history})):
        given = [k for k, v in {**others, **extra}.items() if v not in (None, False)]
        if on and given:
            raise SystemExit(f"{mode} prints only its own table; drop {', '.join(given)}")
    if args.history:
        print_history(args.run_dir, args.member, args.history, args.until)
        return
    try:
        program, st = restore_member(args.run_dir, args.member, args.step)
    except checkpoint.CheckpointError as e:
        raise SystemExit(str(e)) from e
    if args.rewards:
        print_rewards(program, st, jax.random.PRNGKey(args.seed))
        return
    change = {k: v for k, v in (("cnml_hidden", args.cnml_hidden and tuple(args.cnml_hidden)),
                                ("cnml_outer_points", args.cnml_outer_points))
              if v is not None}
    make = Program
    if args.balanced_negatives:
        logits = cell_balanced_logits(np.asarray(st.main.ag), int(st.main.size),
                                      args.balanced_negatives)
        make = functools.partial(BalancedNegatives, logits=logits)
    if change or args.balanced_negatives:
        program = make(dataclasses.replace(program.config, **change))
        st = retrain_cnml(program, st, args.cnml_epochs or max(int(st.cnml_epochs), 1))
    final = np.asarray(program.env.final_goal)
    dist = lambda x: np.linalg.norm(np.asarray(x) - final, axis=-1)  # noqa: E731
    cand = valid_candidates(program, st)
    if len(cand) == 0:
        raise SystemExit("the pool holds no trajectory that moved")
    key = jax.random.PRNGKey(args.seed)
    p = np.asarray(program.p_cnml(st, jnp.asarray(cand), key))
    d = dist(cand)
    print(f"{program.config.env}, {len(cand)} candidate states; nearest to the final goal "
          f"{d.min():.2f}")
    print("| distance to final goal | candidates | mean p | max p |\n|---|---|---|---|")
    for lo, hi in zip(BANDS[:-1], BANDS[1:], strict=True):
        m = (d >= lo) & (d < hi)
        if m.any():
            print(f"| [{lo}, {hi}) | {m.sum()} | {p[m].mean():.3f} | {p[m].max():.3f} |")
    print(f"proposed goals (state): distance mean {dist(st.goals).mean():.2f}, "
          f"min {dist(st.goals).min():.2f}")
    reproposed = proposals(program, st, make)
    for name, goals in reproposed.items():
        print(f"re-proposed, {name}: distance mean {dist(goals).mean():.2f}, "
              f"min {dist(goals).min():.2f}, max {dist(goals).max():.2f}")
    if args.path:
        print_path(program, st, cand, p, jax.random.fold_in(key, 1), reproposed)


if __name__ == "__main__":
    main()
