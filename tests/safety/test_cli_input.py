"""Bad command-line input to every program: one clear line naming what is wrong, a nonzero exit,
never a traceback."""

import pytest

from tests import shipped


def _cli(name):
    import importlib

    module, _, fn = name.partition(":")
    return getattr(importlib.import_module(module), fn or "main")


QS = shipped.quickstep_json()
EVAL = "eval --trials 1 --seconds 1 --out /tmp/x"
CASES = [
    ("onboard.daemon", "--duration -1"),
    ("onboard.daemon", "--duration nan"),
    ("onboard.daemon", "--config /nonexistent/service.toml"),
    ("onboard.daemon", "--log-level LOUD"),
    ("sim.hil", "--seconds 0"),
    ("sim.hil", "--seconds -5"),
    ("sim.hil", "--seconds nan"),
    ("sim.hil", "--seconds 1e12"),
    ("sim.hil", "--system bogus --seconds 1"),
    ("sim.hil", "--bundle /nonexistent --seconds 1"),
    ("sim.hil", "--calibration /nonexistent.toml --seconds 1"),
    ("sim.hil", "--heading-deg inf --seconds 1"),
    ("sim.hil", "--out /proc/x --seconds 1"),
    ("sim.bench", "--steps 0"),
    ("sim.bench", "--physics-dt -0.001"),
    ("sim.render", "--seconds nan"),
    ("sim.render", "--system bogus --seconds 1"),
    ("sim.render", "--every 0"),
    ("sim.bench_onboard", "--seconds 0"),
    ("sim.bench_onboard", "--bundle /nonexistent --seconds 1"),
    ("toolchain.cli", f"eval --quickstep {QS} --trials 0 --out /tmp/x"),
    ("toolchain.cli", f"eval --quickstep {QS} --seconds -1 --out /tmp/x"),
    ("toolchain.cli", f"eval --quickstep {QS} --system bogus --trials 1 --seconds 1 --out /tmp/x"),
    ("toolchain.cli", f"{EVAL} --bundle /nonexistent"),
    ("toolchain.cli", f"{EVAL} --quickstep /nonexistent.json"),
    ("toolchain.cli", f"{EVAL} --policy /nonexistent.onnx"),
    ("toolchain.cli", f"eval --quickstep {QS} --seconds 1e12 --trials 1 --out /tmp/x"),
    ("toolchain.cli", f"{EVAL} --quickstep {QS} --planner 0"),
    ("toolchain.cli", f"{EVAL} --quickstep {QS} --planner 4 --planner-replan 0"),
    ("toolchain.cli", f"{EVAL} --quickstep {QS} --planner 4 --planner-horizon 2 --planner-replan 3"),
    ("toolchain.cli", "train --config /nonexistent.toml --out /tmp/x"),
    ("toolchain.cli", "knn --quickstep /nonexistent.json --out /tmp/x"),
    ("toolchain.cli", "quickstep --trials 0 --out /tmp/x.json"),
    ("toolchain.cli", "quickstep --trial-seconds nan --out /tmp/x.json"),
    ("toolchain.cli", "bundle --quickstep /nonexistent.json --classifier /nonexistent.onnx --out /tmp/x"),
    ("calibration.wizard", "--config /nonexistent.toml"),
    ("calibration.wizard", "--repeats 0"),
    ("calibration.wizard", "--layer-tolerance nan"),
    ("sim.technician", "--repeats -1"),
    ("onboard.bus.tcphub", "--port 70000"),
    ("onboard.calibration_file", "--check /nonexistent.toml"),
    ("onboard.bus.codec", "--bogus"),
    ("sim.fuzz", "--frames 0"),
    ("sim.bench_onboard", "--flood -5"),
]  # fmt: skip
CLI_CASES = [(p, a.split()) for p, a in CASES]


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    ("program", "argv"), CLI_CASES, ids=[f"{p}:{' '.join(a)}" for p, a in CLI_CASES]
)
def test_bad_command_line_input_gives_one_clear_line_and_a_nonzero_exit(program, argv, capsys):
    if program.startswith(("sim", "toolchain", "calibration")):
        pytest.importorskip("dartpy")
    main = _cli(program)
    try:
        rc = main(argv)
    except SystemExit as err:
        rc = err.code if isinstance(err.code, int) else 1
    err_text = capsys.readouterr().err.strip()
    assert rc not in (0, None), f"exit code {rc}"
    lines = [x for x in err_text.splitlines() if x.strip()]
    assert len(lines) == 1, err_text
    assert "Traceback" not in err_text
    assert any(tok in lines[0] for tok in argv if len(tok) >= 3), "the line names what is wrong"
