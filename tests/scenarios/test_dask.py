"""Sweeps on a Dask cluster: the same CSV as the local run, and a dead worker costs a retry."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("distributed")

from scenarios.trials import _run_dask
from swarmloc.errors import ConfigError


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def test_cli_retention_on_a_local_cluster_gives_the_local_csv(tmp_path: Path) -> None:
    args = [sys.executable, "-m", "swarmapp", "experiment", "retention", "--quick",
            "--trials", "1", "--seed", "3"]
    local = subprocess.run([*args, "--jobs", "1", "--out", str(tmp_path / "a")],
                           capture_output=True, text=True, timeout=300)
    assert local.returncode == 0, local.stderr
    dask = subprocess.run([*args, "--scheduler", "local:2", "--out", str(tmp_path / "b")],
                          capture_output=True, text=True, timeout=300)
    assert dask.returncode == 0, dask.stderr
    a, b = _rows(tmp_path / "a" / "retention.csv"), _rows(tmp_path / "b" / "retention.csv")
    assert len(a) == len(b) > 0
    for x, y in zip(a, b, strict=True):
        assert {k: v for k, v in x.items() if k != "latency_s"} == {
            k: v for k, v in y.items() if k != "latency_s"
        }
    assert (tmp_path / "b" / "retention_starts.csv").read_text() == (
        tmp_path / "a" / "retention_starts.csv"
    ).read_text()


def test_a_worker_dying_mid_sweep_costs_a_retry_not_the_sweep(tmp_path: Path) -> None:
    marker = str(tmp_path / "died")

    # defined here, not at module level: cloudpickle then ships it by value (this test
    # module is not importable on the workers)
    def dies_once(marker: str, k: int) -> list[dict[str, int]]:
        # the first worker to run task 2 exits; the scheduler reruns the task elsewhere
        if k == 2 and not os.path.exists(marker):
            Path(marker).write_text("died")
            os._exit(1)
        return [{"task": k}]

    done: list[int] = []
    out = _run_dask(dies_once, [(marker, k) for k in range(6)], "local:2", lambda: done.append(1))
    assert Path(marker).read_text() == "died"  # a worker really died
    assert [chunk[0]["task"] for chunk in out] == list(range(6))  # every trial, in task order
    assert len(done) == 6  # progress counted each trial once


@pytest.mark.parametrize("bad", ["local:0", "local:x", "http://host:8786", "tcp://"])
def test_bad_scheduler_is_rejected_with_what_is_allowed(bad: str) -> None:
    with pytest.raises(ConfigError, match=r"scheduler must be 'tcp://HOST:PORT' .* or 'local:N'"):
        _run_dask(print, [], bad, lambda: None)
