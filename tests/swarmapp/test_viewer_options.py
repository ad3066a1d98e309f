"""The viewer's command-line options: ports, and what they need."""

from __future__ import annotations

import subprocess
import sys

import pytest

from scenarios.model import load_scenario
from swarmapp.station.outputs import ViewerOptions, error_scale
from swarmloc.errors import ConfigError

CLI = [sys.executable, "-m", "swarmapp"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--web-port", "0"], "--web-port needs --serve"),
        (["--grpc-port", "0"], "--grpc-port needs --serve or --spawn"),
        (["--serve", "--web-port", "70000"], "--web-port must be"),
    ],
)
def test_port_flags_without_their_viewer_or_out_of_range_are_one_line_and_exit_1(args, message) -> None:
    proc = subprocess.run([*CLI, "run", "tiny", *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1, proc.stderr
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and message in err[0], proc.stderr


def test_viewer_ports_are_validated() -> None:
    assert ViewerOptions(serve=True, web_port=0, grpc_port=0).web_port == 0
    with pytest.raises(ConfigError, match="--grpc-port"):
        ViewerOptions(spawn=True, grpc_port=-1)


def test_error_scale_is_1_2_5_and_grows_with_the_swarm_over_the_ranging_sigma() -> None:
    default = error_scale(load_scenario("default"))  # 1000 m cube, sigma 0.5 m
    assert default == 100.0
    assert error_scale(load_scenario("tiny")) in {1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0}
    assert error_scale(object()) == 1.0  # nothing to go by: true scale
    # 1000 UAVs ~95 m apart (sigma 0.5 m): the volume alone says 200, the spacing caps it at 50
    big = load_scenario("swarm-1000")
    assert error_scale(big) == 50.0
    assert 3 * big.localization.range_sigma_m * error_scale(big) <= (3000 * 3000 * 300 / 1000) ** (1 / 3)
