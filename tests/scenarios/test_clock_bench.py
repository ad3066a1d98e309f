"""``swarmloc bench clocks``: the table, and that the timed estimator is the real one."""

from __future__ import annotations

import io

from scenarios.clock_bench import measure, run
from swarmapp.cli import build_parser


def test_bench_clocks_prints_a_row_per_size_with_the_estimates_errors() -> None:
    buf = io.StringIO()
    (res,) = run(quick=True, out=buf, sizes=(50,))
    assert len(res.update_s) == 4 and all(t > 0 for t in res.update_s)
    assert res.pairs == 50 * 49 // 2  # every pair of the all-linked L = 50 swarm
    # a filter that does not solve (or solves wrongly) would not reach the clock targets
    assert res.offset_rms_ns < 1.0 and res.skew_rms_ppm < 0.01
    assert 0.5 < res.offset_rms_ns / res.offset_std_ns < 2.0
    row = next(line for line in buf.getvalue().splitlines() if line.split()[:1] == ["50"])
    assert row.split()[1:3] == ["4", "1225"]


def test_bench_clocks_is_a_bench_target() -> None:
    assert build_parser().parse_args(["bench", "clocks", "--quick"]).target == "clocks"
    assert measure(50, rounds=2).size == 50
