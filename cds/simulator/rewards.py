"""The reward: the paper's eq. 9 with its sign fixed, plus a death penalty.

Paid once per block, additively: the step cost (-0.1, or -0.5 when the action broke a
safety rule) plus +1 in the block the patient is discharged alive, or the death
penalty in the block the patient dies. So a discharge block pays 0.9 (0.5 after an
unsafe action) and a death block -2.1 (-2.5). All values are configurable.

The death penalty (-2) is larger than the step costs of a whole 72-hour stay (18 x -0.1
= -1.8): with a smaller one, dying early would earn more than surviving to the horizon
in the ICU, and a learner would be rewarded for it.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class RewardConfig:
    discharge: float = 1.0  # task completed: discharged alive
    unsafe: float = -0.5  # the action broke a safety rule (replaces the step cost)
    step: float = -0.1  # any other block
    death: float = -2.0  # added in the block the patient dies
