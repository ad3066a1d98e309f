from __future__ import annotations

import math

from swarmapp.report import fmt, median


def test_fmt_and_median_leave_missing_values_out():
    assert fmt(0.12345) == "0.123" and fmt(0.5, 1, scale=100) == "50.0"
    assert fmt(None) == fmt(math.nan) == fmt(math.inf) == "—"
    assert median([3.0, None, math.nan, 1.0, 2.0]) == 2.0
    assert math.isnan(median([None, math.nan]))
