"""Calibration wizard: ``python -m calibration`` / ``superball-calibrate``.

Run once per robot and after repairs, beside the robot with its cables unhooked from their far
end caps (or with the modules on the bench), over the same bus configuration and DBC as the
onboard service. Steps (``docs/calibration.md``):

1. bus check: all 24 modules answer, no faults, each module's encoder follows its own commands;
2. spool model: the wizard turns every spool to a few positions, the technician measures the
   cable lengths; L = L_zero - r0 theta - kappa theta^2 / 2 is fitted per spool (layering);
   after ``--repeats`` rounds it offers more rounds of the spools whose layering term is not yet
   known to ``--layer-tolerance``, and asks only those;
3. motor response: a velocity step per spool gives the time constant; PID gains by the rule in
   ``calibration.fit.pid_gains``;
4. tracking test: the new gains and models follow a commanded rest-length wave;
5. output: the calibration file the onboard service loads, a report with plots; a file whose fits
   are implausible is refused with the reasons;
6. bottom-triangle data: the cables hooked back, the robot rolled onto faces and its
   accelerometers recorded on each; the bundle's kNN classifier is retrained for this robot's
   module mounting (``calibration.faces``) and a new bundle written.

Progress is saved after every answer (``--state``); a run that stops resumes where it stopped.
"""

from __future__ import annotations

import argparse
import datetime as dt
import logging
import sys
from pathlib import Path
from typing import Any

import numpy as np

from calibration.bus_check import bus_check, module_list
from calibration.errors import (
    EXIT_BUS,
    EXIT_OK,
    EXIT_REFUSED,
    EXIT_USAGE,
    BusProblem,
    LinkError,
    NoAnswer,
)
from calibration.faces_step import faces_step
from calibration.fit import (
    LAYER_SIGMAS,
    SpoolFit,
)
from calibration.link import RobotLink
from calibration.motors import motor_response, tracking_test
from calibration.prompts import Prompter, load_answers, parse_text
from calibration.report import write_report
from calibration.spools import POSITIONS_M, fit_all, measure_spools, remeasure
from calibration.state import State
from onboard import cli
from onboard.calibration_file import (
    dump_calibration,
    parse_calibration,
)
from onboard.config import load_config
from onboard.spool import N_SPOOLS, SpoolParams

log = logging.getLogger("calibration")


def _bundle_out(text: str) -> Path:
    """``--bundle-out``: a folder step 6 writes (again, on a rerun); its parent made writable now."""
    p = Path(text)
    cli.output_dir(str(p.parent))
    return p


def _parser() -> argparse.ArgumentParser:
    p = cli.ArgumentParser(
        prog="python -m calibration",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--config",
        type=cli.existing_file,
        help="service TOML (its [bus] and [control].clock are used)",
    )
    p.add_argument(
        "--out",
        type=cli.output_file,
        default="calibration.toml",
        help="calibration file to write (its folder is created if missing)",
    )
    p.add_argument(
        "--report",
        type=cli.output_dir,
        default="calibration-report",
        help="directory for the report (created if missing)",
    )
    p.add_argument(
        "--state", type=cli.output_file, help="progress file (default: <out>.state.json)"
    )
    p.add_argument(
        "--answers",
        type=cli.existing_file,
        help="answers file (TOML or JSON, question id -> answer)",
    )
    p.add_argument(
        "--repeats",
        type=cli.integer(1, 100),
        default=4,
        help="rounds of measurements (3 positions) at least",
    )
    p.add_argument(
        "--layer-tolerance",
        type=cli.number(0.0, 1.0),
        default=0.02,
        help="then more rounds of the spools whose layering term is not known to within this "
        f"fraction ({LAYER_SIGMAS:.0f} standard errors); you are asked first (question id "
        "'more'); 0: no more rounds",
    )
    p.add_argument("--max-repeats", type=cli.integer(1, 1000), default=48, help="rounds at most")
    p.add_argument(
        "--faces",
        type=cli.integer(0, 20),
        default=20,
        help="faces to record in step 6 (bottom-triangle data), 3..20; 0 skips the step",
    )
    p.add_argument(
        "--face-seconds", type=cli.number(0.1, 600.0), default=2.0, help="recording per face, s"
    )
    p.add_argument(
        "--bundle",
        type=cli.existing_dir,
        help="bundle whose classifier step 6 retrains (default: the config's)",
    )
    p.add_argument(
        "--bundle-out",
        type=_bundle_out,
        help="where step 6 writes the new bundle folder (default: <out>-bundle)",
    )
    p.add_argument("--log-level", type=cli.log_level, default="WARNING")
    return p


def main(argv: list[str] | None = None) -> int:
    p = _parser()
    a = p.parse_args(argv)
    if a.faces and not 3 <= a.faces <= 20:
        p.error("--faces must be 0 (skip) or 3..20")
    if a.max_repeats < a.repeats:
        p.error("--max-repeats must be at least --repeats")
    try:
        load_config(a.config)
    except (OSError, ValueError) as err:
        p.error(f"--config {a.config}: {cli.one_line(err)}")
    logging.basicConfig(level=a.log_level, format="%(levelname)s %(name)s: %(message)s")
    try:
        ui = Prompter(load_answers(a.answers) if a.answers else None)
        return _run(a, ui)
    except NoAnswer as err:
        print(f"calibration: {err}", file=sys.stderr)
        return EXIT_USAGE
    except (EOFError, KeyboardInterrupt):
        print("\ncalibration: interrupted; progress is saved, run again to resume", file=sys.stderr)
        return 130


def _intro(a: argparse.Namespace, ui: Prompter) -> None:
    ui.say("SUPERball calibration wizard")
    more = (
        f", then offer more rounds of the spools whose layering term is not yet known to "
        f"within {100 * a.layer_tolerance:g} % (up to {a.max_repeats} rounds)"
        if a.layer_tolerance > 0 and a.max_repeats > a.repeats
        else ""
    )
    faces = (
        f"; then, with the cables hooked back, record the accelerometers on {a.faces} "
        "faces and write a bundle whose classifier is retrained for this robot."
        if a.faces
        else "."
    )
    ui.say(
        "It will: check the bus and the module numbering; turn every spool to "
        f"{len(POSITIONS_M)} positions {a.repeats} times and ask you the 24 cable lengths each "
        f"time ({len(POSITIONS_M) * a.repeats * N_SPOOLS} lengths){more}; step-test the motors; "
        f"compute PID gains; run a tracking test; write the calibration file and a report{faces}"
    )
    ui.say(
        "Prepare: the robot on its stand or the modules on the bench, every cable unhooked from "
        "its far end cap so the spools turn freely, a steel rule, the e-stop within reach."
    )


def _resume_or_start(ui: Prompter, state: State) -> bool:
    """Offer to resume a saved run; ask the robot's name; False if the technician is not ready."""
    if state.load() and (state.measurements or state.data.get("faces")):
        where = (
            f"with the calibration file written and {len(state.data.get('faces', {}))} faces "
            "recorded"
            if state.data["steps"].get("calibration_file")
            else f"after {len(state.measurements)} lengths"
        )
        if not ui.yes("resume", f"A previous run stopped {where}. Resume it?"):
            state.data = State.empty()
    if "robot" not in state.data:
        state.data["robot"] = ui.ask("robot", "Robot name", parse_text, "SBv2")
    if not ui.yes("ready", "Ready to start?"):
        ui.say("Nothing done.")
        return False
    state.save()
    return True


def _run(a: argparse.Namespace, ui: Prompter) -> int:
    out = Path(a.out)
    state = State(Path(a.state) if a.state else out.with_name(out.name + ".state.json"))
    _intro(a, ui)
    if not _resume_or_start(ui, state):
        return EXIT_OK
    cfg = load_config(a.config)
    if a.config is None:
        ui.say(
            f"  No --config given: listening on an in-process {cfg.bus.interface} bus, not on the "
            "robot's (for the robot: --config /etc/superball/service.toml)."
        )
    else:
        ui.say(f"  Bus: {cfg.bus.interface} {cfg.bus.channel} (from {a.config})")
    link = RobotLink(cfg).start()
    try:
        written = state.data["steps"].get("calibration_file")
        bus_check(link, ui)
        if written and Path(written).is_file():
            ui.say(f"\n  steps 2-5 done before: {written}")
        else:
            measure_spools(link, ui, state, a.repeats, a.layer_tolerance, a.max_repeats)
            rc = _model_and_output(a, ui, link, state, cfg)
            if rc != EXIT_OK:
                return rc
        return faces_step(a, ui, link, state, cfg)
    except (BusProblem, LinkError) as err:
        ui.say(f"\n  STOP: {err}")
        return EXIT_BUS
    finally:
        link.close()


def _model_and_output(
    a: argparse.Namespace, ui: Prompter, link: RobotLink, state: State, cfg: Any
) -> int:
    """Steps 2 (the fits), 3, 4 and 5: the calibration file and the report, or a refusal."""
    fits = _fit_or_remeasure(link, ui, state)
    problems = [f"module {m}: {'; '.join(f.problems)}" for m, f in enumerate(fits) if not f.ok]
    motors = motor_response(link, ui)
    problems += motors.problems()
    gains = motors.gains(1.0 / cfg.control.pid_rate_hz)
    track_rms = None
    spools = SpoolParams(
        np.array([f.radius_m for f in fits]),
        np.array([f.layer_m_per_rad for f in fits]),
        np.array([f.length_at_zero_m for f in fits]),
    ) if not problems else None  # fmt: skip
    if spools is not None:
        tracking = tracking_test(link, ui, spools, gains)
        track_rms, bad = tracking.rms_m, tracking.failures(gains)
        if len(bad):
            problems.append(
                f"tracking RMS more than twice the expected lag on modules {module_list(bad)}"
            )
    ui.say("\n== Step 5/6: output ==")
    report = write_report(Path(a.report), fits, motors.fits, gains, track_rms, state, problems)
    if problems or spools is None or track_rms is None:
        ui.say("  REFUSED to write a calibration file:")
        for pr in problems:
            ui.say(f"    - {pr}")
        ui.say(f"  report: {report}")
        return EXIT_REFUSED
    out = Path(a.out)
    text = dump_calibration(
        spools,
        gains,
        date=dt.date.today().isoformat(),
        robot=state.data["robot"],
        residual_m=np.array([f.residual_m for f in fits]),
        comment=(
            "Written by the calibration wizard (python -m calibration).\n"
            "motor time constants, ms: "
            + " ".join(f"{1000 * mo.tau_s:.0f}" for mo in motors.fits)
            + "\ntracking RMS, mm: "
            + " ".join(f"{1000 * x:.2f}" for x in track_rms)
        ),
    )
    parse_calibration(text, str(out))  # the service must be able to load what we write
    out.write_text(text)
    ui.say(f"  wrote {out} and {report}")
    state.data["steps"]["calibration_file"] = str(out)
    state.data["steps"]["report"] = str(report)
    state.save()
    return EXIT_OK


def _fit_or_remeasure(link: RobotLink, ui: Prompter, state: State) -> list[SpoolFit]:
    """The spool fits; while some are refused, offer to measure only those spools again (their
    earlier lengths are kept in the progress file under ``replaced``)."""
    while True:
        fits = fit_all(state)
        bad = [m for m, f in enumerate(fits) if not f.ok]
        if not bad:
            return fits
        ui.say("\n  The spool model does not fit on modules " + module_list(bad) + ":")
        for m in bad:
            ui.say(f"    - module {m}: {'; '.join(fits[m].problems)}")
        qid = "remeasure." + ".".join(f"{m:02d}" for m in bad)
        n = sum(1 for x in state.measurements if x["module"] in bad)
        if not ui.yes(qid, f"Measure only these spools again ({n} lengths)?"):
            return fits
        state.data.setdefault("replaced", []).extend(
            x for x in state.measurements if x["module"] in bad
        )
        remeasure(link, ui, state, bad)
