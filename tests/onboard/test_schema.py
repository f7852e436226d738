"""Issue 19: one validation approach for the three configuration files (``onboard.schema``):
the service's TOML, the calibration file and a training experiment refuse a wrong type, an
unknown key and an out-of-range value the same way, naming the key."""

import pytest

from onboard.calibration_file import nominal_text, parse_calibration
from onboard.config import parse_config
from onboard.schema import ConfigError


def _experiment(text):
    pytest.importorskip("torch")
    from toolchain.gps.run import parse_experiment

    return parse_experiment(text)


CASES = [
    (
        parse_config,
        "[control]\ndebounce = 2.5\n",
        "[control] debounce: expected `int`, got `float`",
    ),
    (parse_config, "[control]\ndebounse = 2\n", "unknown key 'debounse' in [control]"),
    (parse_config, "[limits]\nstale_s = 9.0\n", "[limits] stale_s must be a finite number in"),
    (
        parse_calibration,
        nominal_text().replace("kp = 8", "kp = true", 1),
        "[spool 0] kp: expected `float`, got `bool`",
    ),
    (
        parse_calibration,
        nominal_text().replace("kp = 8", "kq = 8", 1),
        "unknown key 'kq' in [spool]",
    ),
    (
        parse_calibration,
        nominal_text().replace("radius_m = 0.0089", "radius_m = 0.09", 1),
        "[spool 0] radius_m 0.09 is implausible",
    ),
    (_experiment, "epochs = true\n", "epochs: expected `int`, got `bool`"),
    (_experiment, "[cstep]\nt_subb = 3\n", "unknown key 't_subb' in [cstep]"),
    (_experiment, "[cstep]\nstep_kl = -1.0\n", "[cstep] step_kl: expected `float` > 0"),
]


@pytest.mark.parametrize("parse, text, says", CASES)
def test_every_config_file_refuses_the_same_way(parse, text, says):
    with pytest.raises(ConfigError if parse is not parse_calibration else ValueError) as err:
        parse(text)
    assert says in str(err.value), str(err.value)


def test_a_good_file_of_each_kind_parses():
    assert parse_config("[control]\ndebounce = 2\n").control.debounce == 2
    assert len(parse_calibration(nominal_text()).pid) == 24
    assert _experiment("rollouts = 4\n[cstep]\nt_sub = 5\n").gps.cstep.t_sub == 5


def test_a_service_config_written_as_toml_reads_back_equal():
    """Issue 21: programs that start the service (sim.hil) build a ServiceConfig and write it
    with onboard.config.to_toml instead of TOML by string concatenation."""
    from dataclasses import replace

    from onboard.bus.transport import BusConfig
    from onboard.config import ControlConfig, FilesConfig, ServiceConfig, to_toml

    cfg = ServiceConfig(
        bus=BusConfig("tcp", "45001"),
        control=ControlConfig(clock="bus", heading_deg=12.5, debounce=2),
        files=FilesConfig(bundle='models/a "quoted" name', calibration=""),
        duration_s=3.0,
    )
    assert parse_config(to_toml(cfg)) == cfg
    assert parse_config(to_toml(replace(cfg, duration_s=0.0))).duration_s == 0.0
