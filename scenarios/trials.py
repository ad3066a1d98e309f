"""Trial running shared by the studies: seeds, parallel workers, CSV.

A trial draws its own generator from ``SeedSequence([seed, point, trial])``, so a
sweep is deterministic for a seed whatever the number of workers or their order.
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from swarmloc.entry import limit_blas_threads
from swarmloc.errors import ConfigError

__all__ = ["StudyOutput", "run_parallel", "trial_rng", "write_csv"]


@dataclass(frozen=True)
class StudyOutput:
    """What a study wrote: the CSV of every trial and the figure."""

    csv_path: Path
    png_path: Path
    rows: list[dict[str, Any]]
    extra: tuple[Path, ...] = ()


def trial_rng(seed: int, point: int, trial: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, point, trial]))


def _single_threaded(fn: Callable[..., list[dict[str, Any]]], *task: Any) -> list[dict[str, Any]]:
    """One trial; its worker process gets one BLAS thread at its first trial (trials are
    the parallel unit)."""
    limit_blas_threads(1)
    return fn(*task)


def run_parallel(
    fn: Callable[..., list[dict[str, Any]]],
    tasks: Sequence[tuple[Any, ...]],
    *,
    n_jobs: int,
    description: str,
    progress: bool,
) -> list[dict[str, Any]]:
    """Run ``fn(*task)`` for every task on joblib workers, in task order, with a progress bar."""
    from joblib import Parallel, delayed
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    rows: list[dict[str, Any]] = []
    results: Iterable[list[dict[str, Any]]] = Parallel(n_jobs=n_jobs, return_as="generator")(
        delayed(_single_threaded)(fn, *task) for task in tasks
    )
    with Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        disable=not progress,
        transient=False,
    ) as bar:
        job = bar.add_task(description, total=len(tasks))
        for chunk in results:
            rows.extend(chunk)
            bar.advance(job)
    return rows


def write_csv(path: Path, rows: list[dict[str, Any]]) -> Path:
    if not rows:
        raise ConfigError(f"no rows to write to {path}")
    fields: list[str] = []
    for row in rows:
        fields.extend(k for k in row if k not in fields)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    return path


