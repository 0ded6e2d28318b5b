"""The result tables: steps to 0.9, medians with unreached seeds, the side-by-side comparison."""

import csv
import json
import os

import numpy as np
import pytest
import scipy.stats

from experiments import compare, report


def _write_csv(path, steps, success, dist=None):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["env_steps", "eval/success_rate", "train/goal_to_final"])
        for i, (s, p) in enumerate(zip(steps, success, strict=True)):
            w.writerow([s, p, "" if dist is None else dist[i]])


def test_median_steps_counts_unreached_seeds_as_beyond_the_budget():
    assert report.median_steps([30, 10, 20]) == 20
    assert report.median_steps([30, None, 10, None, 20]) == 30  # sorted: 10 20 30 inf inf
    assert report.median_steps([10, None, None]) == np.inf
    assert report.median_steps([10, 20, None, None]) == np.inf  # (20 + inf) / 2
    assert np.isnan(report.median_steps([]))


def test_report_write_tables_a_sweep(tmp_path):
    sweep = tmp_path / "sweep"
    for m, succ in (("000_a", [0.0, 0.5, 0.9, 1.0]), ("001_b", [0.0, 0.2, 0.3, 0.8])):
        os.makedirs(sweep / m)
        (sweep / m / "config.json").write_text(json.dumps({"env": "PointUMaze"}))
        with open(sweep / m / "metrics.jsonl", "w") as f:
            for i, p in enumerate(succ):
                f.write(json.dumps({"env_steps": 1000 * (i + 1), "wall_s": 1.0 + i,
                                    "train/goal_to_final": 5.0 - i,
                                    "goals": [[1.0 * i, 0.0], [2.0, 1.0 * i]]}) + "\n")
                f.write(json.dumps({"env_steps": 1000 * (i + 1), "wall_s": 1.5 + i,
                                    "eval/success_rate": p}) + "\n")
    table = report.write(str(sweep), str(tmp_path / "out"), "t")
    assert [t["steps_to_0.9"] for t in table] == [3000, None]
    assert [t["final_success"] for t in table] == [1.0, 0.8]
    # the last 10% of 4,000 env steps holds only the evaluation at 4,000
    assert [t["late_success"] for t in table] == [1.0, 0.8]
    with open(tmp_path / "out" / "000_a.csv") as f:
        rows = list(csv.DictReader(f))
    # each eval row carries the latest training metric logged before it
    assert [float(r["train/goal_to_final"]) for r in rows] == [5.0, 4.0, 3.0, 2.0]
    assert (tmp_path / "out" / "curriculum.png").stat().st_size > 10_000
    assert [t["band_exit"] for t in table] == [None, None]  # these rows hold no Q metrics
    assert not (tmp_path / "out" / "critics.png").exists()
    text = (tmp_path / "out" / "summary.md").read_text()
    assert "Seeds reaching 0.9: 1 / 2" in text and "not reached by half the seeds" in text
    # rounds 1 s apart, 1,000 env steps per member each, 2 members
    assert "Rounds of 1,000 env steps per member: median 1.00 s, mean 1.00 s, so 2,000 member " \
           "env steps/s over 2 members" in text


def test_round_time_is_the_median_and_mean_round_of_the_program_clock():
    rec = lambda s, w, **k: {"env_steps": s, "wall_s": w, **k}  # noqa: E731
    # compilation before the first round's end, a resume's reload between 3,000 and 4,000,
    # an evaluation logged as a record of its own, and the run's final evaluation
    records = [rec(1000, 40.0), rec(2000, 42.5), rec(2000, 42.7, **{"eval/success_rate": 0}),
               rec(3000, 45.0), rec(4000, 90.0), rec(5000, 92.5),
               rec(5000, 99.0, final=True, **{"eval/success_rate": 0})]
    # Δ wall: 2.5, 2.5, 45 (the reload: left out of the mean), 2.5
    assert report.round_time(records) == (2.5, 2.5, 1000)
    # a meta-NML round 4× the typical one counts in the mean: Δ wall 1, 1, 4, 1, 1
    walls = [10.0, 11.0, 12.0, 16.0, 17.0, 18.0]
    assert report.round_time([rec(1000 * (i + 1), w) for i, w in enumerate(walls)]) \
        == (1.0, 1.6, 1000)
    assert report.round_time(records[:1]) is None
    assert report.round_time([rec(1000, 1.0), rec(2000, 2.0), rec(4000, 3.0)]) is None


def test_member_rows_place_evaluations_at_the_evaluated_policy():
    """Rows of a run that evaluates inside the next round's collect (eval/env_steps = the
    round's start): each row at the evaluated policy's env steps, with the training metrics
    of the round that ended there; the final evaluation counts where it measured a later policy
    than the last row, and not where it repeats the last row's."""
    per = 500
    recs = []
    for r in range(4):  # round r: trains on [r·500, (r+1)·500); even rounds evaluate their start
        rec = {"round": r, "env_steps": (r + 1) * per, "wall_s": 10.0 * (r + 1),
               "train/goal_to_final": 9.0 - r}
        if r % 2 == 0:
            rec |= {"eval/success_rate": 0.25 * r, "eval/env_steps": r * per}
        recs.append(rec)
    final = {"env_steps": 4 * per, "wall_s": 41.0, "eval/success_rate": 1.0,
             "eval/env_steps": 4 * per, "final": True}
    rows = report.member_rows(recs + [final])
    assert [(r["env_steps"], r["eval/success_rate"]) for r in rows] == [
        (0, 0.0), (1000, 0.5), (2000, 1.0)]
    # round 2's evaluation measured the policy round 1 ended with: round 1's metric
    assert [r["train/goal_to_final"] for r in rows] == ["", 8.0, 6.0]
    assert [r["wall_s"] for r in rows] == ["", 20.0, 40.0]
    # an evaluation after its round (no eval/env_steps) repeated by the final one: one row
    after = [{"env_steps": 500, "wall_s": 1.0, "train/goal_to_final": 3.0,
              "eval/success_rate": 0.5}, {"env_steps": 500, "eval/success_rate": 0.5,
                                          "final": True}]
    assert [(r["env_steps"], r["train/goal_to_final"]) for r in report.member_rows(after)] == [
        (500, 3.0)]


def test_band_exit_is_the_first_of_three_evaluations_above_the_band_after_inside():
    def rows(q, top=2.0):
        return [{"env_steps": 6000 * i, "sac/q_mean": a, "sac/q_band_high": top}
                for i, a in enumerate(q)]

    # above from the start (the critics' first outputs) does not count until Q was inside
    assert report.band_exit(rows([3, 3, 3, -4, 3, 5, 9, -1])) == 24000
    # two in a row are not three; equal to the top is inside; below the bottom is no exit above
    assert report.band_exit(rows([0, 3, 3, 2, 3, 3, 2, -1e4, -1e4, -1e4])) is None
    # the run of three may end at the last row
    assert report.band_exit(rows([0, 0, 0, 0, 0, 3, 3, 3])) == 30000
    # never inside: no exit; rows without Q metrics (""); no rows
    assert report.band_exit(rows([3, 3, 3, 3])) is None
    assert report.band_exit([{"env_steps": 0, "sac/q_mean": "", "sac/q_band_high": ""}] * 3) is None
    assert report.band_exit([]) is None


def test_late_mean_averages_the_last_share_of_the_run():
    steps = np.arange(1, 21) * 1000  # 1k … 20k
    success = np.linspace(0.0, 1.0, 20)
    # last 10%: env steps ≥ 18,000, the last three evaluations
    assert report.late_mean(steps, success) == pytest.approx(np.mean(success[-3:]))
    # the last 50%: ≥ 10,000, the last eleven
    assert report.late_mean(steps, success, 0.5) == pytest.approx(np.mean(success[-11:]))
    with pytest.raises(ValueError, match="env steps against"):
        report.late_mean(steps, success[:-1])


def test_compare_table_and_figure(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    os.makedirs(a)
    os.makedirs(b)
    steps = [0, 2000, 4000, 6000]
    _write_csv(a / "s0.csv", steps, [0, 0.3, 0.9, 1.0], [8, 6, 4, 2])
    _write_csv(a / "s1.csv", steps, [0, 0.9, 1.0, 1.0], [8, 5, 3, 1])
    _write_csv(a / "s2.csv", steps, [0, 0.1, 0.2, 0.95], [8, 7, 6, 5])
    _write_csv(b / "s0.csv", steps[:3], [0, 0, 0])  # ran shorter, no curriculum distance
    _write_csv(b / "s1.csv", steps[:3], [0, 0.9, 0.4])
    folders = {label: compare.load_folder(d)
               for label, d in compare.parse_folder_args([f"{a}=A", str(b)]).items()}
    assert list(folders) == ["A", "b"]
    lines = compare.summary_rows(folders)
    assert lines[0].endswith("| vs A, Mann–Whitney p |")
    # b's p: a tie at 2k, so scipy's tie-corrected normal approximation
    p_b = f"{scipy.stats.mannwhitneyu([4000, 2000, 6000], [np.inf, 2000]).pvalue:.2g}"
    assert lines[2] == "| A | 3 / 3 | 4.0k, 2.0k, 6.0k | 4.0k | 1.0, 1.0, 0.9 | 6,000 | — |"
    assert lines[3] == f"| b | 1 / 2 | —, 2.0k | — | 0.0, 0.4 | 4,000 | {p_b} |"
    x, mean, se = compare.seed_curves(folders["A"], "train/goal_to_final")
    np.testing.assert_array_equal(x, steps)
    y = np.array([[8, 6, 4, 2], [8, 5, 3, 1], [8, 7, 6, 5]], float)
    np.testing.assert_allclose(mean, y.mean(0))
    np.testing.assert_allclose(se, scipy.stats.sem(y, axis=0))
    _, mean_b, _ = compare.seed_curves(folders["b"], "train/goal_to_final")
    assert np.all(np.isnan(mean_b))
    compare.plot(folders, str(tmp_path / "cmp.png"), "t")
    assert (tmp_path / "cmp.png").stat().st_size > 10_000


def test_compare_p_value_and_horizon(tmp_path):
    steps = list(range(0, 14001, 2000))
    for name, first in [("a", [1, 2, 3]), ("b", [4, 5, 6])]:  # index of the first ≥ 0.9
        os.makedirs(tmp_path / name)
        for i, k in enumerate(first):
            _write_csv(tmp_path / name / f"s{i}.csv", steps, [float(j >= k) for j in range(8)])
    folders = {d: compare.load_folder(str(tmp_path / d)) for d in "ab"}
    # a's three seeds all before b's: the exact two-sided p is 2 / C(6, 3) = 0.1
    assert compare.mann_whitney_p([2000, 4000, 6000], [8000, 10000, 12000]) == pytest.approx(0.1)
    assert compare.summary_rows(folders)[3].endswith("| 14,000 | 0.1 |")
    # cut at 8k: b's seeds at 10k and 12k become "never", and the rows stop at 8k
    short = {d: compare.cut(s, 8000, d) for d, s in folders.items()}
    p = scipy.stats.mannwhitneyu([2000, 4000, 6000], [8000, np.inf, np.inf]).pvalue
    assert compare.summary_rows(short)[3] == (
        f"| b | 1 / 3 | 8.0k, —, — | — | 1.0, 0.0, 0.0 | 8,000 | {p:.2g} |")
    with pytest.raises(ValueError, match="'b': a seed ran only 14,000 env steps, fewer than "
                                         "the horizon 16,000"):
        compare.cut(folders["b"], 16000, "b")


def test_mean_se_leaves_out_missing_values():
    y = np.array([[1.0, 2.0, np.nan], [3.0, np.nan, np.nan], [5.0, 7.0, np.nan]])
    mean, se = report.mean_se(y)
    np.testing.assert_allclose(mean[:2], [3.0, 4.5])
    np.testing.assert_allclose(se[:2], scipy.stats.sem(y[:, :2], axis=0, nan_policy="omit"))
    assert np.isnan(mean[2]) and np.isnan(se[2])


def test_compare_rejects_bad_folders(tmp_path):
    os.makedirs(tmp_path / "empty")
    with pytest.raises(ValueError, match="no per-seed CSV"):
        compare.load_folder(str(tmp_path / "empty"))
    os.makedirs(tmp_path / "bad")
    with open(tmp_path / "bad" / "s0.csv", "w") as f:
        f.write("env_steps,x\n1,2\n")
    with pytest.raises(ValueError, match="eval/success_rate"):
        compare.load_folder(str(tmp_path / "bad"))
    with pytest.raises(ValueError, match="given twice"):
        compare.parse_folder_args(["x/a=A", "y/b=A"])
    os.makedirs(tmp_path / "skew")
    _write_csv(tmp_path / "skew" / "s0.csv", [0, 2000], [0, 1])
    _write_csv(tmp_path / "skew" / "s1.csv", [0, 3000], [0, 1])
    with pytest.raises(ValueError, match="share their evaluation steps"):
        compare.seed_curves(compare.load_folder(str(tmp_path / "skew")), "eval/success_rate")
