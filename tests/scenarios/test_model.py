from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import numpy as np
import pytest

from scenarios.model import (
    RNG_PURPOSES,
    MotionSpec,
    Scenario,
    load_scenario,
    packaged_scenarios,
    scenario_from_dict,
)
from swarmloc.errors import ScenarioError

REQUIRED = {"default", "paper-fig4", "large", "lossy", "tiny"}


def write(tmp_path: Path, text: str, name: str = "x.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_required_scenarios_are_packaged() -> None:
    assert REQUIRED <= set(packaged_scenarios())


@pytest.mark.parametrize("name", sorted(packaged_scenarios()))
def test_every_packaged_scenario_loads_by_name_and_path(name: str) -> None:
    by_name = load_scenario(name)
    by_path = load_scenario(packaged_scenarios()[name])
    assert by_name == by_path
    assert by_name.name == name
    assert by_name.description, "every packaged scenario says what it shows"
    text = packaged_scenarios()[name].read_text(encoding="utf-8")
    assert text.lstrip().startswith("#"), "every packaged scenario starts with a comment"


def test_packaged_scenarios_have_the_issue_parameters() -> None:
    default = load_scenario(None)
    assert default.size == 50
    assert default.volume.box_m == (1000.0, 1000.0, 1000.0)
    assert default.ranging.model == "otfs"
    assert default.motion.kind != "static" and default.motion.speed_mps == 10.0
    assert default.rounds.count == 20
    fig4 = load_scenario("paper-fig4")
    assert fig4.size == 50 and fig4.motion.kind == "static"
    assert fig4.volume.box_m == (1000.0, 1000.0, 1000.0)
    assert fig4.localization.method == "paper" and fig4.localization.refine is False
    assert load_scenario("large").size == 500
    lossy = load_scenario("lossy")
    assert lossy.network.packet_loss == pytest.approx(0.3)
    assert lossy.ranging.nlos_fraction == pytest.approx(0.05)
    tiny = load_scenario("tiny")
    assert tiny.size == 12 and tiny.rounds.count == 3


def test_empty_file_is_the_default_scenario(tmp_path: Path) -> None:
    # default.toml lists every key at its default: it and the dataclass defaults agree.
    default = load_scenario(None)
    empty = load_scenario(write(tmp_path, ""))
    assert dataclasses.replace(empty, name="default", description=default.description) == default


def test_round_trip_through_dict() -> None:
    for name in packaged_scenarios():
        s = load_scenario(name)
        assert scenario_from_dict(s.to_dict(), source="again") == s


def test_side_m_and_infinite_range(tmp_path: Path) -> None:
    s = load_scenario(write(tmp_path, "[volume]\nside_m = 250\n[ranging]\nmax_range_m = inf\n"))
    assert s.volume.box_m == (250.0, 250.0, 250.0)
    assert math.isinf(s.ranging.max_range_m)
    assert isinstance(s.volume.box_m[0], float)


def test_updated_changes_and_validates() -> None:
    s = load_scenario("tiny")
    t = s.updated({"rounds.count": 7, "seed": 3})
    assert t.rounds.count == 7 and t.seed == 3 and t.size == s.size
    with pytest.raises(ScenarioError, match=r"\[rounds\]\.count must be an int >= 1; got 0"):
        s.updated({"rounds.count": 0})
    with pytest.raises(ScenarioError, match=r"unknown key 'rounds\.cnt'"):
        s.updated({"rounds.cnt": 2})


def test_rng_streams_are_independent_and_reproducible() -> None:
    s = load_scenario("tiny")
    draws = {p: s.rng(p).random() for p in RNG_PURPOSES}
    assert len(set(draws.values())) == len(RNG_PURPOSES)
    assert s.rng("air").random() == draws["air"]
    assert s.updated({"seed": 13}).rng("air").random() != draws["air"]
    with pytest.raises(ScenarioError, match="purpose must be one of"):
        s.rng("weather")


# ------------------------------------------------------------------ validation errors


@pytest.mark.parametrize(
    ("text", "message"),
    [
        # unknown keys
        ("[motion]\nsped = 3\n", r"\[motion\] has unknown key 'sped'; allowed: kind, speed_mps"),
        (
            "colour = 'red'\n",
            r"unknown top-level key 'colour'; allowed: name, description, seed, \[swarm\]",
        ),
        ("[wind]\nspeed = 3\n", r"unknown top-level key 'wind'"),
        # wrong types
        (
            "[motion]\nspeed_mps = 'fast'\n",
            r"\[motion\]\.speed_mps must be a finite number >= 0 and <= 343; got 'fast'",
        ),
        ("[swarm]\nsize = 50.5\n", r"\[swarm\]\.size must be an int >= 4 and <= 100000; got 50\.5"),
        ("[swarm]\nsize = true\n", r"\[swarm\]\.size must be an int .*; got True"),
        ("[network]\nsigning = 1\n", r"\[network\]\.signing must be true or false; got 1"),
        ("motion = 3\n", r"\[motion\] must be a table of keys; got 3"),
        ("seed = -1\n", r"seed must be an int >= 0 .*; got -1"),
        ("name = 5\n", r"name must be a string; got 5"),
        # out of range / bad choice
        (
            "[motion]\nspeed_mps = -3\n",
            r"\[motion\]\.speed_mps must be a finite number >= 0 and <= 343; got -3",
        ),
        (
            "[motion]\nkind = 'teleport'\n",
            r"\[motion\]\.kind must be one of 'static', 'constant-velocity', 'random-waypoints', 'formation-flight'; got 'teleport'",
        ),
        (
            "[ranging]\nretention = 0\n",
            r"\[ranging\]\.retention must be a finite number > 0 and <= 1; got 0",
        ),
        ("[ranging]\nretention = 1.5\n", r"\[ranging\]\.retention must be .*; got 1\.5"),
        (
            "[ranging]\nsigma_m = nan\n",
            r"\[ranging\]\.sigma_m must be a finite number >= 0; got nan",
        ),
        (
            "[ranging]\nnlos_bias_m = [200, 20]\n",
            r"\[ranging\]\.nlos_bias_m must be a list \[low, high\].*; got \[200, 20\]",
        ),
        (
            "[ranging]\nnlos_fraction = 1.0\n",
            r"\[ranging\]\.nlos_fraction must be a finite number >= 0 and < 1; got 1\.0",
        ),
        (
            "[ranging]\nmodel = 'sonar'\n",
            r"\[ranging\]\.model must be one of 'otfs', 'otfs-abstract', 'gaussian'; got 'sonar'",
        ),
        ("[volume]\nbox_m = [100, 100]\n", r"\[volume\]\.box_m must be a list of 3 numbers > 0"),
        (
            "[volume]\nside_m = 100\nbox_m = [1, 2, 3]\n",
            r"\[volume\] takes side_m or box_m, not both",
        ),
        ("[volume]\nside_m = -5\n", r"\[volume\]\.side_m must be a finite number > 0; got -5"),
        ("[otfs]\nM = 2\n", r"\[otfs\]\.M must be an int >= 4 and <= 4096; got 2"),
        (
            "[network]\npacket_loss = 1\n",
            r"\[network\]\.packet_loss must be a finite number >= 0 and < 1; got 1",
        ),
        (
            "[network]\npacket_loss = 0.3\nburst_length = 1.2\n",
            r"\[network\]\.burst_length must be 1 \(independent\) or >= 1/\(1 - packet_loss\) = 1\.43; got 1\.2",
        ),
        ("[rounds]\nperiod_s = 0\n", r"\[rounds\]\.period_s must be a finite number > 0; got 0"),
        (
            "[localization]\nclusters = 'many'\n",
            r"\[localization\]\.clusters must be 'auto' or an int >= 1; got 'many'",
        ),
        (
            "[localization]\nclusters = 0\n",
            r"\[localization\]\.clusters must be 'auto' or an int >= 1; got 0",
        ),
        (
            "[localization]\nloss = 'l0'\n",
            r"\[localization\]\.loss must be one of 'linear', 'huber'; got 'l0'",
        ),
        (
            "[tracking]\ngate_sigma = 0\n",
            r"\[tracking\]\.gate_sigma must be a finite number > 0; got 0",
        ),
        # cross-field
        (
            "[swarm]\nsize = 10\n[localization]\nclusters = 11\n",
            r"\[localization\]\.clusters must be 'auto' or an int in \[1, 10\]; got 11",
        ),
        (
            "[swarm]\nsize = 6\n[formation]\nkind = 'blobs'\nblobs = 7\n",
            r"\[formation\]\.blobs must be <= \[swarm\]\.size = 6; got 7",
        ),
        (
            "[volume]\nside_m = 100\n[formation]\nkind = 'blobs'\nblob_radius_m = 60\n",
            r"\[formation\]\.blob_radius_m must be <= half the smallest formation edge",
        ),
    ],
)
def test_bad_values_are_rejected_with_the_field_path(
    tmp_path: Path, text: str, message: str
) -> None:
    path = write(tmp_path, text)
    with pytest.raises(
        ScenarioError, match=r"^scenario '" + re.escape(str(path)) + r"': " + message
    ):
        load_scenario(path)


def test_message_matches_the_documented_example(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict({"motion": {"speed_mps": -3}}, source="x.toml")
    assert str(info.value) == (
        "scenario 'x.toml': [motion].speed_mps must be a finite number >= 0 and <= 343; got -3"
    )


def test_malformed_toml(tmp_path: Path) -> None:
    path = write(tmp_path, "[motion\nspeed_mps = 3\n")
    with pytest.raises(ScenarioError, match=r"^scenario '.*x\.toml': not valid TOML: .*line 1"):
        load_scenario(path)


def test_truncated_file(tmp_path: Path) -> None:
    text = packaged_scenarios()["default"].read_text(encoding="utf-8")
    cut = text[: text.index("delta_f_hz = ") + len("delta_f_hz = ")]
    path = write(tmp_path, cut)
    with pytest.raises(
        ScenarioError,
        match=r"^scenario '.*x\.toml': not valid TOML: .*end of document.*truncated\?",
    ):
        load_scenario(path)


def test_truncated_mid_string(tmp_path: Path) -> None:
    path = write(tmp_path, 'description = "a swarm th')
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(path)


def test_not_utf8(tmp_path: Path) -> None:
    path = tmp_path / "x.toml"
    path.write_bytes(b"name = '\xff\xfe'\n")
    with pytest.raises(ScenarioError, match=r"^scenario '.*x\.toml': cannot read"):
        load_scenario(path)


def test_missing_file_and_unknown_name(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match=r"scenario '.*nope\.toml': file not found"):
        load_scenario(tmp_path / "nope.toml")
    with pytest.raises(ScenarioError, match=r"unknown scenario 'nope'; packaged: .*default.*tiny"):
        load_scenario("nope")


def test_sections_validate_on_direct_construction() -> None:
    with pytest.raises(ScenarioError, match=r"\[motion\]\.speed_mps"):
        MotionSpec(speed_mps=-1.0)
    with pytest.raises(ScenarioError, match=r"motion must be a MotionSpec"):
        Scenario(motion={"kind": "static"})  # type: ignore[arg-type]
    s = MotionSpec(speed_mps=np.int64(3))
    assert isinstance(s.speed_mps, float) and s.speed_mps == 3.0


def test_link_budget_table(tmp_path: Path) -> None:
    s = load_scenario(
        write(tmp_path, "[otfs.link_budget]\ntx_power_dbm = 10\nnoise_figure_db = 5\n")
    )
    assert s.otfs.link_budget is not None
    assert s.otfs.link_budget.tx_power_dbm == 10.0 and s.otfs.link_budget.bandwidth_hz is None
    assert load_scenario(None).otfs.link_budget is None
    assert scenario_from_dict(s.to_dict()) == s
    with pytest.raises(ScenarioError, match=r"\[otfs\.link_budget\] has unknown key 'tx_power_w'"):
        load_scenario(write(tmp_path, "[otfs.link_budget]\ntx_power_w = 1\n"))
    with pytest.raises(
        ScenarioError,
        match=r"\[otfs\.link_budget\]: LinkBudget\.noise_figure_db must be >= 0; got -1",
    ):
        load_scenario(write(tmp_path, "[otfs.link_budget]\nnoise_figure_db = -1\n"))


def test_otfs_config_is_built_from_the_section(tmp_path: Path) -> None:
    s = load_scenario(write(tmp_path, "[otfs]\nM = 16\n[otfs.link_budget]\ntx_power_dbm = 10\n"))
    cfg = s.otfs.config()
    assert cfg.M == 16 and cfg.N == 32 and cfg.delta_f_hz == 552.3e3
    assert cfg.link_budget is not None and cfg.link_budget.tx_power_dbm == 10.0
    assert load_scenario(None).otfs.config().link_budget is None


def test_localization_options_are_localize_options(rng: np.random.Generator) -> None:
    from localization import localize

    s = load_scenario("tiny")
    truth = rng.uniform(0, 300, size=(s.size, 3))
    ranges = np.linalg.norm(truth[:, None] - truth[None], axis=-1)
    res = localize(ranges, s.localization.options(), range_sigma=s.localization.range_sigma_m, random_state=0)
    assert res.positions.shape == (s.size, 3)


def test_localization_and_tracking_options() -> None:
    s = load_scenario(None)
    opts = s.localization.options()
    assert opts.method == "proposed" and opts.clusters == "auto" and opts.refine is True
    topts = s.tracking.tracker_options()
    assert topts["accel_std_mps2"] == s.tracking.accel_std_mps2
    assert set(topts) >= {"accel_std_mps2", "meas_std_m", "gate_sigma", "max_coast_rounds"}
    from localization.tracking import SwarmTracker

    tracker = SwarmTracker(**topts)  # the options are exactly the tracker's keywords
    assert tracker.gate_sigma == s.tracking.gate_sigma


BEACONS_TOML = "[anchors]\nbeacons_ned_m = [[0, 0, 0], [1000, 0, 1], [0, 1000, 2], [1000, 1000, 0]]\n"


def test_anchors_and_baro_sections(tmp_path: Path) -> None:
    s = load_scenario(write(tmp_path, BEACONS_TOML + "[baro]\nenabled = true\nnoise_m = 0.8\n"))
    assert s.anchors.count == 4 and s.nodes == s.size + 4
    anchors = s.anchors_model()
    assert anchors.ids.tolist() == [50, 51, 52, 53] and anchors.above
    assert s.baro.enabled and s.baro.noise_m == 0.8
    assert scenario_from_dict(s.to_dict(), source="again") == s
    assert load_scenario(None).anchors_model() is None


def test_truth_is_ned_with_the_floor_above_the_datum(tmp_path: Path) -> None:
    s = load_scenario(write(tmp_path, "[frame]\nfloor_alt_m = 100\n"))
    ned = s.frame.to_ned(np.array([[1.0, 2.0, 30.0]]))
    np.testing.assert_array_equal(ned, [[1.0, 2.0, -130.0]])
    np.testing.assert_array_equal(s.frame.velocity_to_ned(np.array([[1.0, 2.0, 3.0]])), [[1.0, 2.0, -3.0]])


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[frame]\ndatum_lat_deg = 91\n", r"\[frame\]\.datum_lat_deg must be a finite number >= -90 and <= 90; got 91"),
        ("[frame]\ndatum_lon_deg = -181\n", r"\[frame\]\.datum_lon_deg must be .*>= -180.*; got -181"),
        ("[frame]\ndatum_alt_m = 20000\n", r"\[frame\]\.datum_alt_m must be .*<= 10000; got 20000"),
        ("[anchors]\nbeacons_ned_m = [[0, 0, 0], [100, 0, 0]]\n",
         r"\[anchors\]\.beacons_ned_m must be >= 3 \(not collinear, with the ground rule above = true\) anchors; got 2"),
        ("[anchors]\nabove_ground = false\nbeacons_ned_m = [[0, 0, 0], [100, 0, 0], [0, 100, 0], [100, 100, 0]]\n",
         r"\[anchors\]\.beacons_ned_m must be 4 or more anchors not coplanar .*; got coplanar anchors"),
        ("[anchors]\nbeacons_ned_m = [[0, 0, 0], [0, 0, 0.5], [0, 100, 0], [100, 100, 0]]\n",
         r"\[anchors\]\.beacons_ned_m must be anchors at least 1 m apart; got anchors 0 and 1 0\.5 m apart"),
        ("[anchors]\nbeacons_ned_m = [[0, 0, 0], [100, 0]]\n", r"\[anchors\]\.beacons_ned_m must be a list of \[x, y, z\]"),
        ("[frame]\nfloor_alt_m = 10\n[anchors]\nbeacons_ned_m = [[0, 0, -20], [100, 0, 0], [0, 100, 0]]\n",
         r"\[anchors\]\.above_ground must be false, or every beacon at or below the flight volume's floor "
         r"\(z >= -\[frame\]\.floor_alt_m = -10\); got beacon 0 at z = -20"),
        ("[baro]\nnoise_m = 0\n", r"\[baro\]\.noise_m must be a finite number > 0 and <= 10; got 0"),
    ],
)
def test_bad_frame_anchors_and_baro_are_one_line_errors(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(ScenarioError, match=match) as info:
        load_scenario(write(tmp_path, text))
    assert "\n" not in str(info.value)
