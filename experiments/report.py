"""Training results as committed files:  python -m experiments.report SWEEP_DIR OUT_DIR [--label L]

From a sweep directory (one sub-directory per member, each with metrics.jsonl) writes into
OUT_DIR:
- one CSV per member (<member>.csv) with a row per evaluation: env_steps, eval/success_rate, the
  curriculum's distance to the final goal, and what tells a healthy critic from a diverging one
  (Q against the band [r_min, r_max] / (1 − γ), the rewards' range and where positive rewards
  come from, f_φ's statistics) and what OUTPACE's proposals chose from (`curriculum/*`);
- summary.md: per seed the env steps at which eval success first reached 0.9, the last
  evaluation's success, the mean success over the last 10% of the run's env steps, the first
  evaluation with the critics' Q mean above the band of returns, env steps and wall-clock;
  then the median over seeds and the median round's time and member env steps/s;
- curves.png: eval success and curriculum distance to the final goal (paper Fig. 4), mean ±
  standard error over seeds;
- critics.png: each seed's Q mean against the top of the band of returns (where a critic
  diverges; summary.md gives the first evaluation above it, `band_exit`);
- curriculum.png: each seed's training goals on the maze map / the table, coloured by env steps
  (paper Fig. 3), from the goals the sweep logs every round and the env's map;
- <member>.history.jsonl.gz (gzip-compressed JSON lines: each round's goals, the evaluations
  and the proposals' diagnostics, `records.history_records`) and config.json (the run's
  config), from which `experiments.probe_curriculum OUT_DIR --history N` reads the
  curriculum's course as it does from the sweep's own logs.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import warnings

import numpy as np

from experiments.plot import curriculum_panels, env_map, plt  # plt: on the Agg backend
from experiments.records import (
    HISTORY_SUFFIX,
    evaluations,
    history_records,
    load_records,
    logged_goals,
    write_jsonl_gz,
)

COLUMNS = ("env_steps", "wall_s", "eval/success_rate", "eval/final_dist", "eval/goal_to_final",
           "train/goal_to_final", "train/goal_to_final_min", "train/touched_final",
           "train/curriculum_success", "sac/q_mean", "sac/q_band_low",
           "sac/q_band_high", "sac/reward_mean", "sac/reward_max", "sac/pos_main",
           "sac/pos_post", "sac/pos_relabelled", "sac/alpha", "sac/entropy", "f/stat_max",
           "f/stat_std", "f/wasserstein", "curriculum/pool_size", "curriculum/pool_to_final_min",
           "curriculum/goal_p", "curriculum/candidate_p_max", "curriculum/candidate_p_min",
           "curriculum/goal_v", "curriculum/candidate_v_max", "curriculum/goal_v_anchored",
           "curriculum/candidate_v_anchored_max")

# The two panels of every curve figure: column, axis label.
PANELS = (("eval/success_rate", "eval success rate"),
          ("train/goal_to_final", "curriculum goal to final goal"))


def member_rows(records: list[dict]) -> list[dict]:
    """One row per evaluation of a member's `load_records` (`plot.evaluations`), at the env
    steps of the evaluated policy; each training metric from the latest round that logged it
    by then (for an evaluation inside a round's collect, the round before)."""
    evaluated = {id(rec): step for step, rec in evaluations(records)}
    rows, latest = [], {}

    def row(rec: dict, step: int) -> dict:  # rec's own evaluation, the training of `latest`
        return {k: rec[k] if k.startswith("eval/") and k in rec else latest.get(k, "")
                for k in COLUMNS} | {"env_steps": step}

    for rec in records:
        step = evaluated.get(id(rec))
        if step is not None and step < rec["env_steps"]:
            rows.append(row(rec, step))
        if not rec.get("final"):
            latest.update({k: v for k, v in rec.items() if isinstance(v, int | float)})
        if step is not None and step >= rec["env_steps"]:
            rows.append(row(rec, step))
    return rows


def late_mean(env_steps, success, share: float = 0.1) -> float:
    """Mean eval success over the last `share` of the run's env steps (the evaluations at env
    steps ≥ (1 − share) × the last one; env_steps, success: same-length sequences). One
    evaluation of 10 episodes is a noisy estimate; this is the success that lasts."""
    steps, p = np.asarray(env_steps, float), np.asarray(success, float)
    if steps.shape != p.shape or steps.size == 0:
        raise ValueError(f"late_mean: {steps.shape} env steps against {p.shape} success values")
    return float(p[steps >= (1.0 - share) * steps[-1]].mean())


def steps_to(env_steps, success, level: float = 0.9) -> int | None:
    """Env steps of the first evaluation (env_steps, success: same-length sequences) with
    success ≥ level; None if none."""
    for s, p in zip(env_steps, success, strict=True):
        if p >= level:
            return int(s)
    return None


BAND_RUN = 3


def band_exit(rows: list[dict], run: int = BAND_RUN) -> int | None:
    """Env steps of the first of `run` evaluations in a row whose Q mean lies above the band's
    top, r_max / (1 − γ), after the Q mean first lay inside it (at the start the critics'
    outputs are near 0, above a top that negative rewards put below 0). No return of the
    sampled rewards is larger than the top, so a critic above it has left the returns it fits:
    the divergence the logs show before its Q grows geometrically. The top leaves out SAC's
    entropy bonus, so a Q mean slightly above it can be healthy where α·H is large against the
    rewards (critics.png tells the two apart). None if there is no such run, or the rows hold
    no Q metrics."""
    has_q = [r.get("sac/q_mean", "") != "" and r.get("sac/q_band_high", "") != "" for r in rows]
    above = [h and float(r["sac/q_mean"]) > float(r["sac/q_band_high"])
             for r, h in zip(rows, has_q, strict=True)]
    inside = [h and not a for h, a in zip(has_q, above, strict=True)]
    if True not in inside:
        return None
    for i in range(inside.index(True), len(rows) - run + 1):
        if all(above[i:i + run]):
            return int(rows[i]["env_steps"])
    return None


STALL = 10.0  # a round this many times the median or longer is a compilation or a reload


def round_time(records: list[dict]) -> tuple[float, float, int] | None:
    """(median seconds, mean seconds, env steps per member) of a member's rounds, from
    consecutive rounds' wall_s and env_steps in its `load_records` (a sweep logs the program's
    clock, the same for every member). The median is a typical round; the mean also counts the
    rounds that train meta-NML or propose, and so gives the run's throughput. Both leave out
    the first round's compilation, and the mean every round of `STALL` × the median or longer
    (a later piece's first compilation, a resumed call's reload). None with fewer than two
    rounds, or rounds of differing env steps."""
    rounds, seen = [], set()
    for r in records:  # a round's first record (a log may add its evaluation as another)
        if not r.get("final") and "wall_s" in r and r["env_steps"] not in seen:
            seen.add(r["env_steps"])
            rounds.append(r)
    if len(rounds) < 2:
        return None
    dt = np.diff([float(r["wall_s"]) for r in rounds])
    ds = set(np.diff([int(r["env_steps"]) for r in rounds]).tolist())
    if len(ds) != 1:
        return None
    med = float(np.median(dt))
    return med, float(np.mean(dt[dt < STALL * med])), ds.pop()


def median_steps(steps: list[int | None]) -> float:
    """Median over seeds of the steps to 0.9. A seed that never reached it counts as beyond its
    budget (+inf), so the median is inf when half the seeds or more never did; nan for none."""
    return float(np.median([np.inf if s is None else s for s in steps])) if steps else np.nan


def mean_se(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard error of the mean (ddof 1) over seeds of y (seeds, evaluations), nan
    entries left out (a column a curriculum does not log); nan where fewer than two seeds have a
    value (the s.e.) or none (the mean)."""
    n = np.isfinite(y).sum(0)
    with warnings.catch_warnings():  # all-nan columns give nan, which is what is meant
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(y, 0), np.nanstd(y, 0, ddof=1) / np.sqrt(n)


def member_dirs(sweep_dir: str) -> list[str]:
    """The sweep's member sub-directories that hold a metrics.jsonl, sorted by name (the
    sweep names them by index first, so this is member order)."""
    return sorted(d for d in os.listdir(sweep_dir)
                  if os.path.isfile(os.path.join(sweep_dir, d, "metrics.jsonl")))


def write(sweep_dir: str, out: str, label: str) -> list[dict]:
    os.makedirs(out, exist_ok=True)
    members = member_dirs(sweep_dir)
    if not members:
        raise ValueError(f"no member directories with metrics.jsonl under {sweep_dir!r}")
    table = []
    curves = {}
    goals = {}
    timing = None
    for m in members:
        records = load_records(os.path.join(sweep_dir, m))
        timing = timing or round_time(records)
        goals[m] = logged_goals(records)
        write_jsonl_gz(os.path.join(out, m + HISTORY_SUFFIX), history_records(records))
        rows = member_rows(records)
        if not rows:
            continue
        with open(os.path.join(out, f"{m}.csv"), "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=COLUMNS)
            w.writeheader()
            w.writerows(rows)
        curves[m] = rows
        steps, succ = [r["env_steps"] for r in rows], [r["eval/success_rate"] for r in rows]
        table.append({"member": m, "steps_to_0.9": steps_to(steps, succ),
                      "final_success": rows[-1]["eval/success_rate"],
                      "late_success": late_mean(steps, succ),
                      "band_exit": band_exit(rows),
                      "env_steps": int(rows[-1]["env_steps"]),
                      "wall_s": round(float(rows[-1]["wall_s"]), 1)})
    reached = [t["steps_to_0.9"] for t in table if t["steps_to_0.9"] is not None]
    med = median_steps([t["steps_to_0.9"] for t in table])
    lines = [f"# {label}", "",
             "| member | steps to 0.9 | final success | mean success, last 10% of steps | "
             "Q above the band from | env steps | wall-clock (s) |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {t['member']} | {t['steps_to_0.9'] or '—'} | {t['final_success']:.2f} | "
              f"{t['late_success']:.2f} | {t['band_exit'] or '—'} | {t['env_steps']:,} | "
              f"{t['wall_s']} |" for t in table]
    lines += ["", f"Seeds reaching 0.9: {len(reached)} / {len(table)}; median steps to 0.9: "
              + (f"{med:,.0f}" if np.isfinite(med) else "not reached by half the seeds")]
    if timing:
        med, mean, per = timing
        n = len(members)
        lines += ["", f"Rounds of {per:,} env steps per member: median {med:.2f} s, mean "
                  f"{mean:.2f} s, so {n * per / mean:,.0f} member env steps/s over {n} members "
                  f"(the sweep's clock; compilation and reloads, rounds of {STALL:.0f}× the "
                  "median or longer, left out)."]
    with open(os.path.join(out, "summary.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    _plot(curves, os.path.join(out, "curves.png"), label)
    _plot_critics(curves, os.path.join(out, "critics.png"), label)
    with open(os.path.join(sweep_dir, members[0], "config.json")) as f:
        config = json.load(f)
    with open(os.path.join(out, "config.json"), "w") as f:  # the env, for the history's maze
        json.dump(config, f, indent=1)
    # The goals are logged once per round: thin them to ≈ 300 rounds per panel.
    curriculum_panels(goals, env_map(config["env"], tuple(config.get("env_options", ()))),
                      os.path.join(out, "curriculum.png"), label,
                      every=max(1, len(goals[members[0]]) // 300))
    return table


def _plot(curves: dict, path: str, label: str) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    n = min(len(r) for r in curves.values())
    x = np.array([r["env_steps"] for r in next(iter(curves.values()))[:n]], float)
    for ax, (key, _) in zip(axes, PANELS, strict=True):
        y = np.array([[float(r[key]) if r[key] != "" else np.nan for r in rows[:n]]
                      for rows in curves.values()])
        mean, se = mean_se(y)
        for row in y:
            ax.plot(x, row, lw=0.6, alpha=0.35)
        ax.plot(x, mean, lw=2, color="k", label=f"mean ± s.e. (n={len(y)})")
        ax.fill_between(x, mean - se, mean + se, color="k", alpha=0.15)
    finish_panels(fig, axes, path, label)


def _plot_critics(curves: dict, path: str, label: str) -> None:
    """Each member's Q mean against the band's top r_max / (1 − γ) (dashed), on a symlog axis:
    a diverging critic leaves the band and then grows geometrically. Nothing is drawn where no
    row holds Q metrics."""
    with_q = {m: [r for r in rows if r.get("sac/q_mean", "") != ""] for m, rows in curves.items()}
    with_q = {m: rows for m, rows in with_q.items() if rows}
    if not with_q:
        return
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for i, (m, rows) in enumerate(with_q.items()):
        x = [r["env_steps"] for r in rows]
        line, = ax.plot(x, [float(r["sac/q_mean"]) for r in rows], lw=1, label=m)
        ax.plot(x, [float(r["sac/q_band_high"]) for r in rows], "--", lw=0.7,
                color=line.get_color(), label="band top" if i == 0 else None)
    ax.set_yscale("symlog", linthresh=10)
    ax.set(xlabel="env steps", ylabel="Q mean (sampled batch)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    save(fig, path, label)


def finish_panels(fig, axes, path: str, title: str) -> None:
    """Labels, grid and the success axis' range of the two PANELS; saves and closes."""
    for ax, (_, name) in zip(axes, PANELS, strict=True):
        ax.set(xlabel="env steps", ylabel=name)
        ax.grid(alpha=0.3)
    axes[0].set_ylim(-0.05, 1.05)
    axes[0].legend(fontsize=8)
    save(fig, path, title)


def save(fig, path: str, title: str) -> None:
    """Title, layout, a 110-dpi PNG at `path`; closes the figure."""
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("sweep_dir")
    ap.add_argument("out_dir")
    ap.add_argument("--label", default=None)
    args = ap.parse_args()
    table = write(args.sweep_dir, args.out_dir, args.label or os.path.basename(args.sweep_dir))
    print(open(os.path.join(args.out_dir, "summary.md")).read())
    if not table:
        raise SystemExit("no evaluations found")


if __name__ == "__main__":
    main()
