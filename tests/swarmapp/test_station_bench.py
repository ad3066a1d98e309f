"""``swarmloc bench station``: the in-process station path it times is the station's."""

from __future__ import annotations

import io

import numpy as np

from swarmapp.proving.station_bench import STAGES, StationCase, measure_case, write_table


def test_station_bench_runs_every_round_through_decode_localize_track_record(tmp_path):
    res = measure_case(StationCase("tiny", "tiny"), rounds=3, workdir=tmp_path)
    assert res.size == 12
    assert len(res.paths) == 3 and set(res.paths) <= {"cold", "warm", "fallback"}
    assert res.paths[0] == "cold"  # no tracks yet
    for stage in ("decode", "localize", "track", "record", "other", "total"):
        assert len(res.stages[stage]) == 3 and np.all(np.isfinite(res.stages[stage])), stage
    assert np.all(np.isnan(res.stages["uplink"]))  # a relative frame: no uplink
    cpu = np.asarray(res.stages["cpu"])
    assert len(cpu) == 3 and np.all(cpu > 0)  # the station's own CPU time, beside the wall stages
    total = np.asarray(res.stages["total"])
    parts = sum(np.asarray(res.stages[s]) for s in ("decode", "localize", "track", "record"))
    assert np.all(total >= parts * 0.999)  # the total covers its stages
    assert res.localized == [12, 12, 12]
    ratio = np.asarray(res.rmse_m) / np.asarray(res.crlb_m)
    assert np.all(ratio < 2.0), ratio  # the rounds were localized, not just timed
    assert (tmp_path / "12.rrd").stat().st_size > 0
    out = io.StringIO()
    write_table([res], out)
    text = out.getvalue()
    assert all(s in text for s in STAGES) and "tiny" in text
