"""Every curriculum on the two larger point mazes, through real training rounds: the U-maze
checks of the per-method test files, repeated where the comparison's GPU runs go next
(PointNMaze, PointSpiralMaze). Slow: one small program per (curriculum, maze).

What a proposal must give, judged by the independent wall-cell loop of test_curricula:
- every curriculum: finite goals inside the goal box, the episodes' stored goals finite;
- those that draw goals from the free space (uniform, VDS, ALP-GMM, GoalGAN, PLR): goals in
  free cells with the sampler's margin;
- those that pick achieved states (OUTPACE, HGG): goals outside every wall block (the point
  cannot be inside one);
- `none`: the final goal; CURROT's particles may sit in a wall block (its Euclidean
  interpolation does not know the walls; docs/RESULTS.md), so only the box.
"""

import dataclasses

import jax
import numpy as np
import pytest

from outpace_jax import curricula
from outpace_jax.curricula import uniform
from outpace_jax.trainer import Program, Runner, schedule
from tests.test_curricula import _free_numpy
from tests.test_trainer import TINY

FREE_SAMPLERS = {"uniform", "vds", "alpgmm", "goalgan", "plr"}
ACHIEVED = {"outpace", "hgg"}
ROUNDS = 4


@pytest.mark.slow
@pytest.mark.parametrize("env_name", ["PointNMaze", "PointSpiralMaze"])
@pytest.mark.parametrize("name", list(curricula.CURRICULA))
def test_curriculum_goals_valid_on_the_larger_mazes(name, env_name):
    config = dataclasses.replace(TINY, env=env_name, curriculum=name, vds_candidates=64,
                                 currot_particles=16)
    runner = Runner(Program(config))
    prog = runner.program
    state = runner.init(jax.random.PRNGKey(3), prog.default_hparams())
    lo, hi = (np.asarray(b) for b in uniform.goal_box(prog))
    layout = prog.env.layout
    proposals = 0
    for r in range(ROUNDS):
        plan = schedule(config, r)
        state, _ = runner.train_round(state, plan)
        proposals += bool(plan.propose)
        goals = np.asarray(state.goals)
        assert goals.shape == (config.num_goals, 2)
        assert np.isfinite(goals).all(), (r, goals)
        assert np.all((goals >= lo - 1e-6) & (goals <= hi + 1e-6)), (r, goals)
        if name in FREE_SAMPLERS:
            assert _free_numpy(layout, goals, uniform.FREE_MARGIN).all(), (r, goals)
        elif name in ACHIEVED:
            assert _free_numpy(layout, goals, 0.0).all(), (r, goals)
        elif name == "none":
            np.testing.assert_array_equal(goals, np.tile(np.asarray(prog.env.final_goal),
                                                         (config.num_goals, 1)))
    assert proposals >= 2 or name == "none"
    stored = np.asarray(state.main.goal)[: int(state.main.size)]
    assert stored.shape[0] > 0 and np.isfinite(stored).all()
