"""Calibration wizard: ``python -m calibration`` / ``superball-calibrate``.

Run once per robot and after repairs, beside the robot with its cables unhooked from their far
end caps (or with the modules on the bench), over the same bus configuration and DBC as the
onboard service. Steps (``docs/calibration.md``):

1. bus check: all 24 modules answer, no faults, each module's encoder follows its own commands;
2. spool model: the wizard turns every spool to a few positions, the technician measures the
   cable lengths; L = L_zero - r0 theta - kappa theta^2 / 2 is fitted per spool (layering);
3. motor response: a velocity step per spool gives the time constant; PID gains by the rule in
   ``calibration.fit.pid_gains``;
4. tracking test: the new gains and models follow a commanded rest-length wave;
5. output: the calibration file the onboard service loads, a report with plots; a file whose fits
   are implausible is refused with the reasons.

Progress is saved after every answer (``--state``); a run that stops resumes where it stopped.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from calibration.fit import MotorFit, SpoolFit, fit_motor, fit_spool, pid_gains
from calibration.link import PERIOD_S, LinkError, RobotLink
from calibration.prompts import NoAnswer, Prompter, load_answers, parse_number, parse_text
from onboard.calibration_file import (
    NOMINAL_PID,
    PidGains,
    dump_calibration,
    parse_calibration,
    pid_arrays,
)
from onboard.config import load_config
from onboard.pid import SpoolPid
from onboard.spool import N_SPOOLS, SpoolParams

log = logging.getLogger("calibration")

EXIT_OK, EXIT_USAGE, EXIT_BUS, EXIT_REFUSED = 0, 2, 3, 4
POSITIONS_M = (1.38, 0.98, 0.62)  # nominal-model rest lengths the spools are turned to
# (inside the travel of a spool whose radius or offset is 10 % / 20 mm off nominal)
STATUS_ESTOP, STATUS_HB_LOST = 1 << 4, 1 << 5
LENGTH_RANGE_MM = (200.0, 2500.0)
WAVE_AMPLITUDE_M, WAVE_PERIOD_S = 0.05, 8.0  # tracking test


def plan(repeats: int) -> list[tuple[int, int]]:
    """(position, repeat) in the order measured: back and forth so repeats are independent."""
    out = []
    for r in range(repeats):
        order = range(len(POSITIONS_M)) if r % 2 == 0 else reversed(range(len(POSITIONS_M)))
        out += [(p, r) for p in order]
    return out


class State:
    """What is done so far, saved as JSON after every answer."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.data: dict[str, Any] = {"version": 1, "measurements": [], "steps": {}}

    def load(self) -> bool:
        try:
            d = json.loads(self.path.read_text())
        except (OSError, json.JSONDecodeError):
            return False
        if d.get("version") != 1:
            return False
        self.data = d
        return True

    def save(self) -> None:
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.data, indent=1))
        tmp.replace(self.path)

    @property
    def measurements(self) -> list[dict[str, Any]]:
        return self.data["measurements"]  # type: ignore[no-any-return]


def _module_list(ms: Any) -> str:
    return ", ".join(str(int(m)) for m in ms)


def bus_check(link: Any, ui: Prompter) -> None:
    """Step 1. Raises ``BusProblem`` with the message to show."""
    ui.say("\n== Step 1/5: bus check ==")
    link.wait(0.5)
    t = link.now
    table = link.table
    missing = np.flatnonzero(table.state_time < t - 0.2)
    if len(missing):
        raise BusProblem(
            f"modules missing from the bus: {_module_list(missing)}. Check their power and CAN "
            "wiring (docs/numbering.md gives where each module sits), then run the wizard again."
        )
    estop = np.flatnonzero(table.status & STATUS_ESTOP)
    if len(estop):
        raise BusProblem(f"modules report an e-stop: {_module_list(estop)}. Release it and rerun.")
    ui.say("  all 24 modules answer, no faults")
    # each module's encoder must follow its own motor command and only that one
    wrong = []
    middle = SpoolParams.nominal().angle(np.full(N_SPOOLS, 0.97))
    for m in range(N_SPOOLS):
        before = table.encoder_rad.copy()
        target = np.full(N_SPOOLS, np.nan)
        target[m] = before[m] + (1.0 if before[m] < middle[m] else -1.0)  # away from the ends
        try:
            link.move_to(target, speed_rad_s=4.0, tolerance_rad=0.1, timeout_s=3.0, settle_s=0.0)
        except Exception:  # did not move: reported below
            pass
        moved = np.abs(table.encoder_rad - before) > 0.5
        if not moved[m] or moved.sum() != 1:
            wrong.append((m, np.flatnonzero(moved)))
        print(f"\r  numbering: module {m + 1}/24", end="", file=ui.out, flush=True)
    ui.say("")
    if wrong:
        lines = [
            f"command to module {m} moved encoder(s) {_module_list(got) or 'none'}"
            for m, got in wrong
        ]
        raise BusProblem(
            "the numbering does not match docs/numbering.md: " + "; ".join(lines) + "."
        )
    ui.say("  every module's encoder follows its own command: numbering matches docs/numbering.md")


class BusProblem(RuntimeError):
    pass


def measure_spools(link: Any, ui: Prompter, state: State, repeats: int) -> None:
    """Step 2: turn the spools to each position, ask the 24 lengths."""
    ui.say("\n== Step 2/5: spool model ==")
    ui.say(
        "  At each position, measure every cable from the mark at its spool exit to the centre "
        "of its end loop, pulled straight by hand, in millimetres (steel rule, to 0.5 mm)."
    )
    nominal = SpoolParams.nominal()
    done = {(m["position"], m["repeat"], m["module"]) for m in state.measurements}
    steps = plan(repeats)
    for i, (p, r) in enumerate(steps):
        if all((p, r, m) in done for m in range(N_SPOOLS)):
            continue
        ui.say(
            f"\n  Position {i + 1}/{len(steps)}: turning the spools (nominal {POSITIONS_M[p]:.2f} m) ..."
        )
        target = (
            nominal.angle(np.full(N_SPOOLS, POSITIONS_M[p])) + 0.7 * r
        )  # a fresh spot each repeat
        reached = link.move_to(target)
        for m in range(N_SPOOLS):
            if (p, r, m) in done:
                continue
            mm = ui.ask(
                f"length.p{p}.r{r}.m{m:02d}",
                f"    cable of module {m:02d}: length in mm",
                parse_number(*LENGTH_RANGE_MM, "mm"),
            )
            state.measurements.append(
                {
                    "position": p,
                    "repeat": r,
                    "module": m,
                    "theta_rad": float(reached[m]),
                    "length_m": mm / 1000.0,
                }
            )
            state.save()


def fit_all(state: State) -> list[SpoolFit]:
    fits = []
    for m in range(N_SPOOLS):
        rows = [x for x in state.measurements if x["module"] == m]
        fits.append(
            fit_spool(
                np.array([x["theta_rad"] for x in rows]), np.array([x["length_m"] for x in rows])
            )
        )
    return fits


def motor_response(link: Any, ui: Prompter) -> tuple[list[MotorFit], np.ndarray, np.ndarray]:
    """Step 3: a velocity step on every spool at once."""
    ui.say("\n== Step 3/5: motor response ==")
    nominal = SpoolParams.nominal()
    link.move_to(nominal.angle(np.full(N_SPOOLS, 1.1)))
    cmd, meas = link.step_test(np.ones(N_SPOOLS, dtype=bool), 4.0, 0.8)
    fits = [fit_motor(cmd[:, m], meas[:, m], PERIOD_S) for m in range(N_SPOOLS)]
    taus = [f.tau_s for f in fits]
    ui.say(f"  time constants {1000 * np.nanmin(taus):.0f}-{1000 * np.nanmax(taus):.0f} ms")
    return fits, cmd, meas


def tracking_test(
    link: Any, ui: Prompter, spools: SpoolParams, gains: list[PidGains]
) -> tuple[np.ndarray, np.ndarray]:
    """Step 4: follow a rest-length wave (50 mm amplitude, 8 s period: at most 40 mm/s, half the
    Normal rate limit) for 10 s with the new
    gains and models; returns the RMS error per spool (m) and the error series (m)."""
    ui.say("\n== Step 4/5: tracking test ==")
    mid = 1.0
    link.move_to(spools.angle(np.full(N_SPOOLS, mid)))
    pid = SpoolPid(**pid_arrays(gains))
    phase = np.linspace(0, 2 * np.pi, N_SPOOLS, endpoint=False)

    def theta(s: float) -> np.ndarray:
        wave = np.sin(2 * np.pi * s / WAVE_PERIOD_S + phase) * min(1.0, s)
        return spools.angle(mid + WAVE_AMPLITUDE_M * wave)

    err_rad = link.track(theta, 10.0, pid, np.ones(N_SPOOLS, dtype=bool))
    rate = spools.rate_m_per_rad(link.table.encoder_rad)
    err_m = err_rad * rate[None, :]
    rms = np.sqrt(np.mean(err_m[25:] ** 2, axis=0))  # after the first half second
    ui.say(f"  RMS rest-length error {1000 * rms.min():.1f}-{1000 * rms.max():.1f} mm")
    return rms, err_m


def write_report(
    out_dir: Path,
    fits: list[SpoolFit],
    motors: list[MotorFit],
    gains: list[PidGains],
    track_rms: np.ndarray | None,
    state: State,
    problems: list[str],
) -> Path:
    """``report.md`` and ``spool_fits.png`` in ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = [
        "| module | L_zero m | r0 mm | kappa m/rad^2 | residual mm | tau ms | kp | ki | tracking RMS mm |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for m in range(N_SPOOLS):
        f, mo, g = fits[m], motors[m] if motors else None, gains[m] if gains else None
        rows.append(
            f"| {m} | {f.length_at_zero_m:.4f} | {1000 * f.radius_m:.3f} | {f.layer_m_per_rad:.3e} | "
            f"{1000 * f.residual_m:.2f} | {1000 * mo.tau_s if mo else math.nan:.0f} | "
            f"{g.kp if g else math.nan:.2f} | {g.ki if g else math.nan:.2f} | "
            f"{1000 * track_rms[m] if track_rms is not None else math.nan:.2f} |"
        )
    verdict = (
        "**Refused**: " + "; ".join(problems) if problems else "All fits plausible; file written."
    )
    text = "\n".join(
        [
            "# Calibration report",
            "",
            f"Date: {dt.date.today().isoformat()}. Measurements: {len(state.measurements)}.",
            "",
            verdict,
            "",
            *rows,
            "",
            "![spool fits](spool_fits.png)",
            "",
        ]
    )
    (out_dir / "report.md").write_text(text)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(4, 6, figsize=(18, 10), sharex=True)
        for m, ax in enumerate(axes.ravel()):
            rows_m = [x for x in state.measurements if x["module"] == m]
            th = np.array([x["theta_rad"] for x in rows_m])
            y = np.array([x["length_m"] for x in rows_m])
            f = fits[m]
            if len(th) and np.isfinite(f.radius_m):
                model = f.length_at_zero_m - f.radius_m * th - 0.5 * f.layer_m_per_rad * th * th
                ax.plot(th, 1000 * (y - model), "o", ms=3)
            ax.axhline(0, color="k", lw=0.5)
            ax.set_title(f"module {m}" + ("" if f.ok else " (!)"), fontsize=9)
        fig.supxlabel("encoder angle, rad")
        fig.supylabel("measured - fitted length, mm")
        fig.tight_layout()
        fig.savefig(out_dir / "spool_fits.png", dpi=80)
        plt.close(fig)
    except Exception as err:  # plotting is a nicety; the report text is what matters
        log.warning("no plot: %s", err)
    return out_dir / "report.md"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m calibration",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--config", help="service TOML (its [bus] and [control].clock are used)")
    p.add_argument("--out", default="calibration.toml", help="calibration file to write")
    p.add_argument("--report", default="calibration-report", help="directory for the report")
    p.add_argument("--state", help="progress file (default: <out>.state.json)")
    p.add_argument("--answers", help="answers file (TOML or JSON, question id -> answer)")
    p.add_argument("--repeats", type=int, default=4, help="measurements per position")
    p.add_argument("--log-level", default="WARNING")
    a = p.parse_args(argv)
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


def _run(a: argparse.Namespace, ui: Prompter) -> int:
    out = Path(a.out)
    state = State(Path(a.state) if a.state else out.with_name(out.name + ".state.json"))
    ui.say("SUPERball calibration wizard")
    ui.say(
        "It will: check the bus and the module numbering; turn every spool to "
        f"{len(POSITIONS_M)} positions {a.repeats} times and ask you the 24 cable lengths each "
        f"time ({len(POSITIONS_M) * a.repeats * N_SPOOLS} lengths); step-test the motors; "
        "compute PID gains; run a tracking test; write the calibration file and a report."
    )
    ui.say(
        "Prepare: the robot on its stand or the modules on the bench, every cable unhooked from "
        "its far end cap so the spools turn freely, a steel rule, the e-stop within reach."
    )
    if state.load() and state.measurements:
        if not ui.yes(
            "resume",
            f"A previous run stopped after {len(state.measurements)} lengths. Resume it?",
        ):
            state.data = {"version": 1, "measurements": [], "steps": {}}
    if "robot" not in state.data:
        state.data["robot"] = ui.ask("robot", "Robot name", parse_text, "SBv2")
    if not ui.yes("ready", "Ready to start?"):
        ui.say("Nothing done.")
        return EXIT_OK
    state.save()
    cfg = load_config(a.config)
    link = RobotLink(cfg).start()
    try:
        try:
            bus_check(link, ui)
            measure_spools(link, ui, state, a.repeats)
        except (BusProblem, LinkError) as err:
            ui.say(f"\n  STOP: {err}")
            return EXIT_BUS
        fits = fit_all(state)
        problems = [f"module {m}: {'; '.join(f.problems)}" for m, f in enumerate(fits) if not f.ok]
        motors, _, _ = motor_response(link, ui)
        problems += [
            f"module {m} motor: {'; '.join(f.problems)}" for m, f in enumerate(motors) if not f.ok
        ]
        gains = []
        for mo in motors:
            if mo.ok:
                kp, ki, kd = pid_gains(mo.tau_s, 1.0 / cfg.control.pid_rate_hz)
                gains.append(PidGains(kp, ki, kd, NOMINAL_PID.max_velocity_rad_s))
            else:
                gains.append(NOMINAL_PID)
        track_rms = None
        if not problems:
            spools = SpoolParams(
                np.array([f.radius_m for f in fits]),
                np.array([f.layer_m_per_rad for f in fits]),
                np.array([f.length_at_zero_m for f in fits]),
            )
            track_rms, _ = tracking_test(link, ui, spools, gains)
            # a P-dominated position loop lags a wave of speed amplitude A w by A w / kp: the
            # expected RMS is that over sqrt 2; twice it (plus 1 mm of measurement) is a failure
            kp = np.array([g.kp for g in gains])
            expected = WAVE_AMPLITUDE_M * (2 * np.pi / WAVE_PERIOD_S) / kp / np.sqrt(2)
            bad = np.flatnonzero(track_rms > 2 * expected + 0.001)
            if len(bad):
                problems.append(
                    f"tracking RMS more than twice the expected lag on modules {_module_list(bad)}"
                )
        ui.say("\n== Step 5/5: output ==")
        report = write_report(Path(a.report), fits, motors, gains, track_rms, state, problems)
        if problems:
            ui.say("  REFUSED to write a calibration file:")
            for pr in problems:
                ui.say(f"    - {pr}")
            ui.say(f"  report: {report}")
            return EXIT_REFUSED
        text = dump_calibration(
            spools,
            gains,
            date=dt.date.today().isoformat(),
            robot=state.data["robot"],
            residual_m=np.array([f.residual_m for f in fits]),
            comment=(
                "Written by the calibration wizard (python -m calibration).\n"
                "motor time constants, ms: "
                + " ".join(f"{1000 * mo.tau_s:.0f}" for mo in motors)
                + "\ntracking RMS, mm: "
                + " ".join(f"{1000 * x:.2f}" for x in track_rms)  # type: ignore[union-attr]
            ),
        )
        parse_calibration(text, str(out))  # the service must be able to load what we write
        out.write_text(text)
        state.path.unlink(missing_ok=True)  # done: a new run starts afresh
        ui.say(f"  wrote {out} and {report}")
        return EXIT_OK
    finally:
        link.close()


if __name__ == "__main__":
    raise SystemExit(main())
