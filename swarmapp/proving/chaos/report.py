"""The campaign table and its ``chaos.json`` / ``chaos.csv``."""

from __future__ import annotations

import csv
import json
import logging
import math
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TextIO

from swarmapp.proving.chaos.scoring import CaseResult
from swarmapp.report import fmt

log = logging.getLogger(__name__)


def _fmt_rejected(rej: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(rej.items(), key=lambda kv: -kv[1])) or "0"


def print_table(results: Sequence[CaseResult], *, out: TextIO, title: str = "swarmloc chaos") -> None:
    """The campaign table (rich)."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title, show_lines=True)
    for col, kw in (
        ("case", {}), ("injected", {"max_width": 34}), ("rounds ok/out/sent", {"justify": "right"}),
        ("RMSE m", {"justify": "right"}), ("×clean", {"justify": "right"}), ("tracked ×clean", {"justify": "right"}),
        ("close wait ms", {"justify": "right"}),
        ("rejected (by kind)", {"max_width": 40}), ("crashed?", {"max_width": 24}), ("lost?", {"max_width": 24}),
        ("log lines", {"justify": "right"}), ("verdict", {"max_width": 36}),
    ):
        table.add_column(col, **kw)
    for r in results:
        table.add_row(
            r.name, r.injected, f"{r.rounds_ok}/{r.rounds_out}/{r.rounds_sent}", fmt(r.rmse_m, 3),
            fmt(r.rmse_ratio, 2), fmt(r.tracked_ratio, 2), fmt(1e3 * r.measured.get("assembly_wait_median_s", math.nan), 0),
            _fmt_rejected(r.rejected), r.crashed or "no",
            r.lost or "no", str(r.log_lines), "PASS" if r.passed else "FAIL: " + "; ".join(r.failed),
        )
    console = Console(file=out, width=220)
    console.print(table)
    for r in results:
        if r.notes:
            console.print(f"[bold]{r.name}[/bold]: {r.notes}", highlight=False)


def write_results(results: Sequence[CaseResult], out_dir: Path) -> tuple[Path, Path]:
    """``chaos.json`` (everything) and ``chaos.csv`` (one row per case)."""
    rows = [asdict(r) | {"passed": r.passed} for r in results]
    jpath, cpath = out_dir / "chaos.json", out_dir / "chaos.csv"
    jpath.write_text(json.dumps(rows, indent=1))
    with open(cpath, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["case", "injected", "rounds_ok", "rounds_out", "rounds_sent", "rmse_m", "rmse_ratio",
                    "tracked_ratio", "assembly_wait_median_s", "rejected", "crashed", "lost", "log_lines",
                    "passed", "failed", "seconds"])
        for r in results:
            w.writerow([r.name, r.injected, r.rounds_ok, r.rounds_out, r.rounds_sent, r.rmse_m, r.rmse_ratio,
                        r.tracked_ratio, r.measured.get("assembly_wait_median_s", math.nan),
                        _fmt_rejected(r.rejected), r.crashed, r.lost, r.log_lines, r.passed,
                        "; ".join(r.failed), round(r.seconds, 1)])
    return jpath, cpath
