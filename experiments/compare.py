"""Curricula side by side:  python -m experiments.compare OUT_STEM DIR[=LABEL] DIR[=LABEL] ...

Reads result folders written by `experiments.report` (one CSV per seed, a row per evaluation)
and writes
- OUT_STEM.md: per folder the seeds reaching eval success 0.9, the steps to 0.9 per seed and
  their median (an unreached seed counts as +inf, as in `report`), the final success per seed,
  the env steps the seeds ran, and the two-sided Mann–Whitney p of its steps to 0.9 against the
  first folder's (scipy; an unreached seed ranks after every reached one);
- OUT_STEM.png: eval success and the curriculum goals' distance to the final goal, mean ± standard
  error over seeds, one curve per folder (paper Fig. 5 / Fig. 4).

    python -m experiments.compare docs/results/PointUMaze/curricula \\
        docs/results/PointUMaze/official=outpace docs/results/PointUMaze/official-hgg=hgg

Programs stopped by a time limit end at different env steps, so a seed's "never" means a
different budget in each folder; `--horizon N` cuts every folder at N env steps (each must have
run that far), and every row then answers the same question.
"""

from __future__ import annotations

import argparse
import csv
import os

import numpy as np
import scipy.stats

from experiments.plot import plt
from experiments.report import PANELS, finish_panels, mean_se, median_steps, steps_to


def load_folder(folder: str) -> list[dict[str, np.ndarray]]:
    """One dict per seed CSV in `folder` (sorted by name): column → float array, '' → nan."""
    names = sorted(n for n in os.listdir(folder) if n.endswith(".csv"))
    if not names:
        raise ValueError(f"no per-seed CSV files in {folder!r}")
    seeds = []
    for n in names:
        with open(os.path.join(folder, n), newline="") as f:
            rows = list(csv.DictReader(f))
        if not rows:
            raise ValueError(f"{os.path.join(folder, n)!r} has no rows")
        missing = {"env_steps", "eval/success_rate"} - set(rows[0])
        if missing:
            raise ValueError(f"{os.path.join(folder, n)!r} lacks the column(s) {sorted(missing)}")
        seeds.append({k: np.array([float(r[k]) if r[k] != "" else np.nan for r in rows])
                      for k in rows[0]})
    return seeds


def cut(seeds: list[dict[str, np.ndarray]], horizon: int, label: str) -> list[dict]:
    """The seeds' rows with env_steps ≤ horizon; every seed must have run to the horizon (else
    its unreached 0.9 would mean a smaller budget than the others')."""
    short = [int(s["env_steps"][-1]) for s in seeds if s["env_steps"][-1] < horizon]
    if short:
        raise ValueError(f"{label!r}: a seed ran only {min(short):,} env steps, fewer than the "
                         f"horizon {horizon:,}")
    return [{k: v[s["env_steps"] <= horizon] for k, v in s.items()} for s in seeds]


def mann_whitney_p(a: list[int | None], b: list[int | None]) -> float:
    """Two-sided Mann–Whitney U p-value of two sets of steps to 0.9 (None: never, ranked after
    every reached seed). scipy picks the exact test for small samples without ties."""
    def inf(steps):
        return [np.inf if s is None else s for s in steps]
    return float(scipy.stats.mannwhitneyu(inf(a), inf(b), alternative="two-sided").pvalue)


def summary_rows(folders: dict[str, list[dict]]) -> list[str]:
    """The markdown table, one row per folder (label → seeds); p against the first folder."""
    first = next(iter(folders))
    lines = ["| curriculum | seeds ≥ 0.9 | steps to 0.9, each seed | median "
             f"| final success, each seed | env steps run | vs {first}, Mann–Whitney p |",
             "|---|---|---|---|---|---|---|"]
    to_09 = {label: [steps_to(s["env_steps"], s["eval/success_rate"]) for s in seeds]
             for label, seeds in folders.items()}
    for label, seeds in folders.items():
        steps = to_09[label]
        med = median_steps(steps)
        reached = sum(s is not None for s in steps)
        p = "—" if label == first else f"{mann_whitney_p(to_09[first], steps):.2g}"
        lines.append(
            f"| {label} | {reached} / {len(seeds)} | "
            + ", ".join("—" if s is None else f"{s / 1000:.1f}k" for s in steps)
            + f" | {f'{med / 1000:.1f}k' if np.isfinite(med) else '—'} | "
            + ", ".join(f"{s['eval/success_rate'][-1]:.1f}" for s in seeds)
            + " | " + ", ".join(sorted({f"{int(s['env_steps'][-1]):,}" for s in seeds}))
            + f" | {p} |")
    return lines


def seed_curves(seeds: list[dict], key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, mean and standard error over seeds of column `key`, on the evaluations all seeds ran
    (the seeds of one sweep share their evaluation steps)."""
    n = min(len(s["env_steps"]) for s in seeds)
    x = seeds[0]["env_steps"][:n]
    for s in seeds[1:]:
        if not np.array_equal(s["env_steps"][:n], x):
            raise ValueError("the seeds of one folder must share their evaluation steps")
    y = np.stack([s.get(key, np.full(len(s["env_steps"]), np.nan))[:n] for s in seeds])
    return (x, *mean_se(y))


def plot(folders: dict[str, list[dict]], path: str, title: str) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for (key, _), ax in zip(PANELS, axes, strict=True):
        for label, seeds in folders.items():
            x, mean, se = seed_curves(seeds, key)
            if np.all(np.isnan(mean)):
                continue
            (line,) = ax.plot(x, mean, lw=1.8, label=f"{label} (n={len(seeds)})")
            ax.fill_between(x, mean - se, mean + se, color=line.get_color(), alpha=0.18)
    finish_panels(fig, axes, path, title)


def parse_folder_args(specs: list[str]) -> dict[str, str]:
    """'DIR=LABEL' or 'DIR' (label: the folder's name) → {label: DIR}; labels must be unique."""
    out = {}
    for spec in specs:
        folder, _, label = spec.partition("=")
        label = label or os.path.basename(os.path.normpath(folder))
        if label in out:
            raise ValueError(f"label {label!r} given twice")
        out[label] = folder
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out_stem", help="writes OUT_STEM.md and OUT_STEM.png")
    ap.add_argument("folders", nargs="+", metavar="DIR[=LABEL]")
    ap.add_argument("--title", default=None)
    ap.add_argument("--horizon", type=int, default=None,
                    help="cut every folder at this many env steps (each must have run that far)")
    args = ap.parse_args()
    folders = {label: load_folder(d) for label, d in parse_folder_args(args.folders).items()}
    if args.horizon is not None:
        folders = {label: cut(seeds, args.horizon, label) for label, seeds in folders.items()}
    title = args.title or os.path.basename(os.path.dirname(os.path.abspath(args.out_stem)))
    head = [f"# {title}", ""] + ([f"Every folder cut at {args.horizon:,} env steps.", ""]
                                 if args.horizon is not None else [])
    lines = head + summary_rows(folders)
    os.makedirs(os.path.dirname(os.path.abspath(args.out_stem)), exist_ok=True)
    with open(args.out_stem + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    plot(folders, args.out_stem + ".png", title)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
