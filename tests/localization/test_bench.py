from __future__ import annotations

import io

from localization import bench


def test_quick_bench_prints_every_row_with_finite_numbers():
    buf = io.StringIO()
    bench.run(quick=True, out=buf)
    text = buf.getvalue()
    rows = [line for line in text.splitlines() if line.startswith("| 50 |")]
    assert len(rows) == len(bench.RETENTIONS) * len(bench.ROWS)
    for line in rows:
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert all(c not in ("nan", "inf") for c in cells[4:])
    refined = [line for line in rows if "| proposed (errata fixed) | yes |" in line]
    assert len(refined) == len(bench.RETENTIONS)
    assert sum("| paper (as printed) | no |" in line for line in rows) == len(bench.RETENTIONS)
    for line in refined:
        ratio = float(line.strip("|").split("|")[5])
        assert ratio < 1.3, line
