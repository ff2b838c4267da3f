"""The reward: the paper's eq. 9 with its sign fixed, plus a death penalty.

Paid once per block, additively: the step cost (-0.1, or -0.5 when the action broke a
safety rule) plus +1 in the block the patient is discharged alive, or the death
penalty in the block the patient dies. So a discharge block pays 0.9 (0.5 after an
unsafe action) and a death block -1.1 (-1.5). All values are configurable.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class RewardConfig:
    discharge: float = 1.0  # task completed: discharged alive
    unsafe: float = -0.5  # the action broke a safety rule (replaces the step cost)
    step: float = -0.1  # any other block
    death: float = -1.0  # added in the block the patient dies
