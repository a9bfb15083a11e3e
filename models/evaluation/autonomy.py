"""NVIDIA's DAVE-2 autonomy score and its intervention rule: the one home of both, shared by
the built-in simulator's run metrics (drive_server.sim.metrics) and the real-frame closed loop
(models.evaluation.closedloop). Torch-free.

An intervention happens when the car is more than INTERVENTION_OFFSET_M from the path it should
follow; each one costs INTERVENTION_PENALTY_S of human driving (the paper's 6 s), so
autonomy = (1 - interventions * 6 s / elapsed) * 100, floored at 0.
"""
from __future__ import annotations

INTERVENTION_OFFSET_M = 1.0    # NVIDIA's rule: more than 1 m off the centre is an intervention
INTERVENTION_PENALTY_S = 6.0   # DAVE-2: an intervention costs 6 s of human driving


def autonomy_pct(interventions: int, elapsed_s: float, penalty_s: float = INTERVENTION_PENALTY_S) -> float:
    """NVIDIA's autonomy score in percent, floored at 0 (0 for no elapsed time)."""
    if elapsed_s <= 0:
        return 0.0
    return max(0.0, (1.0 - interventions * penalty_s / elapsed_s) * 100.0)
