"""Numbers a user reads in printed lines are rounded: no `0.8459999999977299 s`."""
from __future__ import annotations

import logging
import re
from pathlib import Path

from models.evaluation.closedloop import evaluate_closed_loop

FIX = Path(__file__).parent / "fixtures"
LONG_FLOAT = re.compile(r"\d+\.\d{5,}")


def test_closed_loop_log_lines_round_their_times(caplog):
    """The baselines' first intervention comes at a time like 4.439999999 s; the line says 4.44 s."""
    with caplog.at_level(logging.INFO, logger="models.evaluation.closedloop"):
        results = evaluate_closed_loop([], [FIX / "lake_a_40"])
    lines = [r.getMessage() for r in caplog.records if " interventions (" in r.getMessage()]
    assert len(lines) == 2 and any(r["first_intervention_s"] is not None for r in results), lines
    for line in lines:
        assert not LONG_FLOAT.search(line), line
        assert re.search(r"first at (\d+(\.\d{1,2})?|None) s", line), line
