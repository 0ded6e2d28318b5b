"""OUTPACE's curriculum (paper Eq. 9–11, Alg. 1 line 3): candidates of the trajectory pool,
costed by meta-NML's uncertainty and f_φ's temporal distance, matched to G+ per trajectory.

The computation stays in `Program.outpace_propose` (trainer.py), beside the meta-NML context
and f_φ scaling it shares with the rollout and the learners; this module is its entry in the
curriculum registry and says what it needs trained.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

from outpace_jax.curricula.base import Curriculum

if TYPE_CHECKING:
    from outpace_jax.trainer import Program, TrainState

__all__ = ["Outpace"]


@dataclasses.dataclass(frozen=True)
class Outpace(Curriculum):
    name: str = "outpace"
    learns_potential: bool = True
    learns_cnml: bool = True

    def propose(self, program: Program, state: TrainState) -> tuple[TrainState, dict]:
        return program.outpace_propose(state)
