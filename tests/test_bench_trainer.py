"""The trainer benchmark's projection weights against the trainer's own schedule."""

from __future__ import annotations

import numpy as np
import pytest

from experiments import bench_trainer
from experiments.bench_trainer import bench_config, calls_per_round
from outpace_jax.config import TrainConfig, cpu_smoke, resolve
from outpace_jax.trainer import horizon, schedule


@pytest.mark.parametrize("kw", [
    dict(env="PointUMaze", preset="official"),
    dict(env="PointUMaze", preset="official", curriculum="none"),
    dict(env="PointUMaze", preset="official", curriculum="hgg", eval_every=2000),
    dict(env="PointSpiralMaze", preset="official", num_envs=4, goal_every_rounds=5, utd=0.5),
    dict(env="PointUMaze", preset="official", num_envs=30, eval_every=2000),  # > 1 per round
    dict(env="PointUMaze", preset="official", num_envs=3, eval_every=2000,
         eval_with_collect=True),
    dict(env="PointUMaze", preset="official", num_envs=4, interleave_updates=True),
])
def test_calls_per_round_equal_the_schedule_counted_over_rounds(kw):
    """Per-round weights = the calls `trainer.schedule` makes, averaged over 600 rounds after
    the seed steps (a whole number of every period in these configs)."""
    cfg = resolve(TrainConfig(**kw))
    per_round = cfg.num_envs * horizon(cfg)
    first = -(-cfg.seed_steps // per_round) + 1  # the first round wholly after the seed steps
    rounds = [schedule(cfg, i) for i in range(first, first + 600)]
    counted = {
        "propose": np.mean([s.propose for s in rounds]),
        "collect": np.mean([not (s.random_actions or s.evaluate_in_collect) for s in rounds]),
        "collect_evaluate": np.mean([s.evaluate_in_collect for s in rounds]),
        "sac": np.mean([s.sac_updates > 0 and not s.sac_in_collect for s in rounds]),
        "f_phi": np.mean([s.f_steps for s in rounds]) / cfg.f_steps,
        "cnml_epoch": np.mean([s.cnml_epochs for s in rounds]),
        "evaluate": np.mean([s.evaluate for s in rounds]),
    }
    got = calls_per_round(cfg)
    assert got.keys() == counted.keys()
    for k in counted:
        assert got[k] == pytest.approx(counted[k], abs=1e-12), k


def test_explicit_settings_win_over_quick_sizes():
    """--quick shrinks what the command line leaves open, never what it names: before, its
    cpu_smoke sizes replaced --set num_envs / goal_every_rounds / eval_every and --utd."""
    sets = {"num_envs": 20, "goal_every_rounds": 1, "eval_every": 10_000}
    cfg = bench_config("AntUMaze", "official", 0.5, sets, quick=True,
                       defaults={"buffer_capacity": 1_000_000})
    assert (cfg.num_envs, cfg.goal_every_rounds, cfg.eval_every, cfg.utd) == (20, 1, 10_000, 0.5)
    smoke = cpu_smoke(TrainConfig(env="AntUMaze", preset="official"))
    # what was not named explicitly is --quick's, the script's defaults included
    assert (cfg.sac_hidden, cfg.buffer_capacity) == (smoke.sac_hidden, smoke.buffer_capacity)
    assert bench_config("AntUMaze", "official", None, {}, quick=True).utd == smoke.utd
    full = bench_config("AntUMaze", "official", None, {}, quick=False,
                        defaults={"buffer_capacity": 1_000_000})
    assert (full.utd, full.buffer_capacity) == (TrainConfig().utd, 1_000_000)


def test_compile_threads_times_the_whole_runs_programs():
    rows = bench_trainer.main(["--quick", "--seeds", "1", "--steps", "1200",
                               "--compile-threads", "2", "--csv", "/dev/null"])
    # the quick run's rounds call random and policy collects, SAC, f_φ, meta-NML, a proposal
    # and the final evaluation: more than four programs, every one compiled before the clock
    # stops
    assert [(r["seeds"], r["threads"]) for r in rows] == [(1, 2)]
    assert rows[0]["programs"] > 4 and rows[0]["compile_s"] > 0
    with pytest.raises(SystemExit):
        bench_trainer.main(["--quick", "--seeds", "1", "--compile-threads", "0"])
