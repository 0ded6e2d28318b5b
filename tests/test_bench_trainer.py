"""The trainer benchmark's projection weights against the trainer's own schedule."""

from __future__ import annotations

import numpy as np
import pytest

from experiments.bench_trainer import calls_per_round
from outpace_jax.config import TrainConfig, resolve
from outpace_jax.trainer import horizon, schedule


@pytest.mark.parametrize("kw", [
    dict(env="PointUMaze", preset="official"),
    dict(env="PointUMaze", preset="official", curriculum="none"),
    dict(env="PointUMaze", preset="official", curriculum="hgg", eval_every=2000),
    dict(env="PointSpiralMaze", preset="official", num_envs=4, goal_every_rounds=5, utd=0.5),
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
        "collect": np.mean([not s.random_actions for s in rounds]),
        "sac": np.mean([s.sac_updates > 0 for s in rounds]),
        "f_phi": np.mean([s.f_steps for s in rounds]) / cfg.f_steps,
        "cnml_epoch": np.mean([s.cnml_epochs for s in rounds]),
        "evaluate": np.mean([s.evaluate for s in rounds]),
    }
    got = calls_per_round(cfg)
    assert got.keys() == counted.keys()
    for k in counted:
        assert got[k] == pytest.approx(counted[k], abs=1e-12), k
