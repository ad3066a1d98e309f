"""Trial running shared by the studies: seeds, parallel workers, CSV.

A trial draws its own generator from ``SeedSequence([seed, point, trial])``, and the
rows are put back in task order before anything is aggregated, so a sweep is
deterministic for a seed whatever the number of workers, where they run, or the
order they finish in. Trials run on joblib workers, or on a Dask distributed cluster
with ``scheduler=`` (``"tcp://HOST:PORT"`` or ``"local:N"``; ``pip install -e
'.[dask]'``): one task per trial, a dead worker's trials rerun elsewhere.
"""

from __future__ import annotations

import csv
import logging
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from swarmloc.entry import limit_blas_threads
from swarmloc.errors import ConfigError

__all__ = ["StudyOutput", "run_parallel", "trial_rng", "write_csv"]

log = logging.getLogger(__name__)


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


def _scheduler_address(scheduler: str) -> tuple[str, int]:
    """("tcp", 0) with the address kept by the caller, or ("local", N); else ConfigError."""
    if scheduler.startswith("local:"):
        count = scheduler.removeprefix("local:")
        if count.isdigit() and int(count) >= 1:
            return "local", int(count)
    elif scheduler.startswith("tcp://") and len(scheduler) > len("tcp://"):
        return "tcp", 0
    raise ConfigError(
        f"scheduler must be 'tcp://HOST:PORT' (a running Dask scheduler) or 'local:N' "
        f"(N >= 1 local worker processes); got {scheduler!r}"
    )


def _run_dask(
    fn: Callable[..., list[dict[str, Any]]],
    tasks: Sequence[tuple[Any, ...]],
    scheduler: str,
    advance: Callable[[], None],
) -> list[list[dict[str, Any]]]:
    """Every task as one Dask future; results put back in task order as they complete."""
    kind, workers = _scheduler_address(scheduler)
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError as exc:
        raise ConfigError(
            f"scheduler {scheduler!r} needs Dask distributed: pip install -e '.[dask]' ({exc})"
        ) from None
    cluster = None
    try:
        if kind == "local":
            cluster = LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None
            )
            client = Client(cluster)
        else:
            try:
                client = Client(scheduler, timeout="20s")
            except (OSError, TimeoutError) as exc:
                raise ConfigError(f"scheduler {scheduler!r}: cannot connect ({exc})") from None
        with client:
            # pure=False: random keys, so runs of other seeds on a shared scheduler never collide
            futures = [client.submit(_single_threaded, fn, *task, pure=False) for task in tasks]
            where = {f: k for k, f in enumerate(futures)}
            out: list[list[dict[str, Any]]] = [[] for _ in tasks]
            for fut in as_completed(futures):
                out[where[fut]] = fut.result()
                advance()
                log.debug("trial %d of %d done", where[fut] + 1, len(tasks))
        return out
    finally:
        if cluster is not None:
            cluster.close()


def run_parallel(
    fn: Callable[..., list[dict[str, Any]]],
    tasks: Sequence[tuple[Any, ...]],
    *,
    n_jobs: int,
    description: str,
    progress: bool,
    scheduler: str | None = None,
) -> list[dict[str, Any]]:
    """Run ``fn(*task)`` for every task — on joblib workers, or on a Dask cluster when
    ``scheduler`` is given — with a progress bar; rows in task order either way."""
    from joblib import Parallel, delayed
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    if scheduler is not None:
        _scheduler_address(scheduler)  # a bad address fails before any work
    rows: list[dict[str, Any]] = []
    with Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        disable=not progress,
        transient=False,
    ) as bar:
        job = bar.add_task(description, total=len(tasks))
        if scheduler is not None:
            for chunk in _run_dask(fn, tasks, scheduler, lambda: bar.advance(job)):
                rows.extend(chunk)
            return rows
        results: Iterable[list[dict[str, Any]]] = Parallel(n_jobs=n_jobs, return_as="generator")(
            delayed(_single_threaded)(fn, *task) for task in tasks
        )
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


