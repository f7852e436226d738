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
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from calibration.faces import face_nodes, face_order
from calibration.fit import (
    LAYER_SIGMAS,
    MotorFit,
    SpoolFit,
    fit_motor,
    layer_precision,
    pid_gains,
)
from calibration.link import PERIOD_S, LinkError, RobotLink
from calibration.prompts import NoAnswer, Prompter, load_answers, parse_text
from calibration.spools import POSITIONS_M, fit_all, measure_spools, remeasure, spool_points
from calibration.state import State
from onboard import cli
from onboard.calibration_file import (
    NOMINAL_PID,
    PidGains,
    dump_calibration,
    parse_calibration,
    pid_arrays,
    with_imu_rotation,
)
from onboard.config import load_config
from onboard.constants import Status
from onboard.features import classifier_features
from onboard.pid import SpoolPid
from onboard.robot.orientation import matrix_to_rotvec, rotvecs_to_matrices
from onboard.spool import N_SPOOLS, SpoolParams

log = logging.getLogger("calibration")

EXIT_OK, EXIT_USAGE, EXIT_BUS, EXIT_REFUSED = 0, 2, 3, 4
STATUS_ESTOP = int(Status.ESTOP_LATCHED)
WAVE_AMPLITUDE_M, WAVE_PERIOD_S = 0.05, 8.0  # tracking test
STILL_GYRO_RAD_S = 0.2  # a face recording with any module turning faster is retaken
FACES_SECTION = "## Bottom-triangle data"  # report.md heading of step 6
MIN_TURNED_ACCURACY = 0.9  # of the recorded samples, by the shipped rows turned alone


def _module_list(ms: Any) -> str:
    return ", ".join(str(int(m)) for m in ms)


def bus_check(link: Any, ui: Prompter) -> None:
    """Step 1. Raises ``BusProblem`` with the message to show."""
    ui.say("\n== Step 1/6: bus check ==")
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


def motor_response(link: Any, ui: Prompter) -> tuple[list[MotorFit], np.ndarray, np.ndarray]:
    """Step 3: a velocity step on every spool at once."""
    ui.say("\n== Step 3/6: motor response ==")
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
    ui.say("\n== Step 4/6: tracking test ==")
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


def record_faces(
    link: Any, ui: Prompter, state: State, faces: list[int], seconds: float
) -> dict[int, np.ndarray]:
    """Step 6, recording: per face, the technician rolls the robot onto it, the wizard records
    ``seconds`` of accelerometer samples at rest. Returns face -> feature rows ``[n, 72]``."""
    ui.say("\n== Step 6/6: bottom-triangle data ==")
    ui.say(
        "  Hook every cable back to its end cap and put the robot on the floor, clear space "
        "around it. For each face named, roll the robot onto it (its three end caps on the "
        f"floor; docs/numbering.md), let go and answer y; the wizard records {seconds:.0f} s "
        "of accelerometer data while the robot rests. Each face follows from the last by "
        "one roll over an edge. Answer n to skip a face."
    )
    rec: dict[str, Any] = state.data.setdefault("faces", {})
    for i, f in enumerate(faces):
        if str(f) in rec:
            continue
        a, b, c = face_nodes(f)
        while True:
            if not ui.yes(
                f"face.{f:02d}",
                f"  Face {i + 1}/{len(faces)}: robot resting on face {f} (end caps {a}, {b}, {c} "
                "on the floor)?",
            ):
                ui.say(f"  face {f} skipped")
                rec[str(f)] = None
                break
            link.wait(0.5)
            accel, gyro = link.record(seconds)
            if len(accel) < 5:
                stale = np.flatnonzero(link.table.accel_time < link.now - 0.5)
                raise BusProblem(
                    f"only {len(accel)} accelerometer samples in {seconds:.1f} s; modules not "
                    f"sending IMU frames: {_module_list(stale) or 'none'}"
                )
            spin = float(np.max(np.linalg.norm(gyro, axis=-1)))
            if spin > STILL_GYRO_RAD_S:
                ui.say(
                    f"  the robot moved while recording (a module turned at {spin:.2f} rad/s, "
                    f"more than {STILL_GYRO_RAD_S}); let it come to rest on face {f}"
                )
                continue
            rec[str(f)] = np.round(classifier_features(accel), 5).tolist()
            state.save()
            ui.say(f"  face {f}: {len(accel)} samples")
            break
    state.save()
    return {int(f): np.asarray(v, dtype=np.float32) for f, v in rec.items() if v}


def retrain_bundle(
    base_dir: Path, out_dir: Path, recorded: dict[int, np.ndarray], robot: str
) -> tuple[list[str], dict[str, Any]]:
    """Step 6, output: the base bundle's classifier retrained for this robot (``calibration.faces``)
    and a new bundle with it in ``out_dir``. Returns (problems, classifier report); nothing is
    written when there are problems."""
    from calibration import faces as fc
    from onboard.bundle import load_bundle, run_onnx, run_onnx_each
    from onboard.errors import BundleError

    try:
        import onnx  # noqa: F401  (the bundle writer's one dependency: the "bundle" extra)
    except ImportError as err:
        return [f"writing a bundle needs onnx: pip install 'superball[bundle]' ({err})"], {}
    from onboard.bundle_writer import knn_graph, knn_predict, knn_rows, write_bundle

    if len(recorded) < 3:
        return [f"{len(recorded)} faces recorded; at least 3 are needed"], {}
    try:
        base = load_bundle(base_dir)
        files = base.manifest["files"]
        blob = (base.path / files["classifier"]["name"]).read_bytes()
        bx, by, k = knn_rows(blob)
        fit = fc.fit_mounts(bx, by, recorded)
    except (BundleError, ValueError) as err:
        return [f"base bundle {base_dir}: {err}"], {}
    problems = fit.problems()
    report: dict[str, Any] = {"bad_faces": fit.bad_faces()}
    rec_x = np.concatenate([recorded[f] for f in fit.faces])
    rec_y = np.concatenate([np.full(len(recorded[f]), f) for f in fit.faces])
    x, y = fc.retrained_rows(bx, by, recorded, fit)  # the turned shipped rows come first
    turned_acc = float(np.mean(knn_predict(x[: len(by)], by, k, rec_x) == rec_y))
    base_acc = float(np.mean(run_onnx(blob, rec_x) == rec_y))
    if turned_acc < MIN_TURNED_ACCURACY:
        problems.append(
            f"the shipped rows turned into this robot's frames recognise {100 * turned_acc:.0f} % "
            f"of the recorded samples (< {100 * MIN_TURNED_ACCURACY:.0f} %)"
        )
    report |= {
        "source": "calibration wizard (python -m calibration, step 6)",
        "robot": robot,
        "base_bundle": str(base_dir),
        "base_classifier_sha256": files["classifier"]["sha256"],
        "faces_recorded": fit.faces,
        "samples_recorded": int(len(rec_y)),
        "k": k,
        "mount_angle_deg": [round(float(x), 2) for x in fit.angle_deg],
        "imu_rotvec_rad": [[round(float(v), 6) for v in matrix_to_rotvec(r)] for r in fit.rotation],
        "face_residual_deg_median": round(float(np.median(fit.residual_deg)), 2),
        "base_accuracy_on_recorded": round(base_acc, 4),
        "turned_rows_accuracy_on_recorded": round(turned_acc, 4),
        "base_report": base.manifest.get("classifier_report", {}),
    }
    if problems:
        return problems, report
    new_blob = knn_graph(x, y, k)
    equal = int(np.sum(run_onnx_each(new_blob, rec_x) == knn_predict(x, y, k, rec_x)))
    if equal != len(rec_y):
        return [
            f"the exported classifier differs from its numpy reference on {len(rec_y) - equal} "
            "samples"
        ], report
    report["rows"] = int(len(y))
    report["onnx_equals_reference_on_recorded"] = equal
    write_bundle(
        out_dir,
        (base.path / files["policy"]["name"]).read_bytes(),
        new_blob,
        bar_length_m=base.bar_length_m,
        controller=str(base.manifest.get("controller", "")),
        system=str(base.manifest.get("training", {}).get("system", "")),
        terrain=str(base.manifest.get("training", {}).get("terrain", "")),
        evaluation=base.manifest.get("evaluation", {}),
        classifier_report=report,
        command=f"python -m calibration --bundle {base_dir} --bundle-out {out_dir}",
        selection=base.manifest.get("selection"),  # the policy's frame rule goes with it
    )
    load_bundle(out_dir)  # the service must accept what we wrote
    return [], report


def faces_report(report: dict[str, Any], problems: list[str], out: Path | None) -> str:
    """The report.md section of step 6."""
    lines = ["", FACES_SECTION, ""]
    if report:
        lines += [
            f"Faces recorded: {len(report['faces_recorded'])} "
            f"({report['samples_recorded']} samples). Module mounting found (degrees from the "
            "design, per module): "
            + ", ".join(f"{m}: {a:.0f}" for m, a in enumerate(report["mount_angle_deg"])),
            "",
            f"Median residual {report['face_residual_deg_median']:.1f} deg. Recorded samples "
            f"recognised by the shipped classifier: {100 * report['base_accuracy_on_recorded']:.1f} %; "
            f"by its rows turned into this robot's frames: "
            f"{100 * report['turned_rows_accuracy_on_recorded']:.1f} %.",
            "",
        ]
    if problems:
        lines += ["**Refused** to write a bundle: " + "; ".join(problems), ""]
    elif out is not None:
        lines += [f"New bundle: `{out}` ({report.get('rows', 0)} classifier rows).", ""]
    return "\n".join(lines)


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
        "| module | L_zero m | r0 mm | kappa m/rad^2 | kappa +- % | residual mm | tau ms | kp | ki "
        "| tracking RMS mm |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    sigma, rel = layer_precision(*spool_points(state))
    for m in range(N_SPOOLS):
        f, mo, g = fits[m], motors[m] if motors else None, gains[m] if gains else None
        rows.append(
            f"| {m} | {f.length_at_zero_m:.4f} | {1000 * f.radius_m:.3f} | {f.layer_m_per_rad:.3e} | "
            f"{100 * LAYER_SIGMAS * rel[m]:.1f} | "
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
            f"Date: {dt.date.today().isoformat()}. Measurements: {len(state.measurements)}. "
            f"Lengths scatter {1000 * sigma:.2f} mm about the fits (pooled); kappa +- is "
            f"{LAYER_SIGMAS:.0f} standard errors of the layering term, relative.",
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
        from onboard.plotting import pyplot

        plt = pyplot()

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
    p.add_argument("--out", default="calibration.toml", help="calibration file to write")
    p.add_argument("--report", default="calibration-report", help="directory for the report")
    p.add_argument("--state", help="progress file (default: <out>.state.json)")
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
        "--bundle-out", help="where step 6 writes the new bundle (default: <out>-bundle)"
    )
    p.add_argument("--log-level", type=cli.log_level, default="WARNING")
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


def _run(a: argparse.Namespace, ui: Prompter) -> int:
    out = Path(a.out)
    state = State(Path(a.state) if a.state else out.with_name(out.name + ".state.json"))
    ui.say("SUPERball calibration wizard")
    ui.say(
        "It will: check the bus and the module numbering; turn every spool to "
        f"{len(POSITIONS_M)} positions {a.repeats} times and ask you the 24 cable lengths each "
        f"time ({len(POSITIONS_M) * a.repeats * N_SPOOLS} lengths)"
        + (
            f", then offer more rounds of the spools whose layering term is not yet known to "
            f"within {100 * a.layer_tolerance:g} % (up to {a.max_repeats} rounds)"
            if a.layer_tolerance > 0 and a.max_repeats > a.repeats
            else ""
        )
        + "; step-test the motors; "
        "compute PID gains; run a tracking test; write the calibration file and a report"
        + (
            f"; then, with the cables hooked back, record the accelerometers on {a.faces} "
            "faces and write a bundle whose classifier is retrained for this robot."
            if a.faces
            else "."
        )
    )
    ui.say(
        "Prepare: the robot on its stand or the modules on the bench, every cable unhooked from "
        "its far end cap so the spools turn freely, a steel rule, the e-stop within reach."
    )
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
        return EXIT_OK
    state.save()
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
        try:
            bus_check(link, ui)
            if written and Path(written).is_file():
                ui.say(f"\n  steps 2-5 done before: {written}")
                return _faces_step(a, ui, link, state, cfg)
            measure_spools(link, ui, state, a.repeats, a.layer_tolerance, a.max_repeats)
            fits = _fit_or_remeasure(link, ui, state)
        except (BusProblem, LinkError) as err:
            ui.say(f"\n  STOP: {err}")
            return EXIT_BUS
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
            kps = np.array([g.kp for g in gains])
            lag_rms = WAVE_AMPLITUDE_M * (2 * np.pi / WAVE_PERIOD_S) / kps / np.sqrt(2)
            bad = np.flatnonzero(track_rms > 2 * lag_rms + 0.001)
            if len(bad):
                problems.append(
                    f"tracking RMS more than twice the expected lag on modules {_module_list(bad)}"
                )
        ui.say("\n== Step 5/6: output ==")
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
        ui.say(f"  wrote {out} and {report}")
        state.data["steps"]["calibration_file"] = str(out)
        state.data["steps"]["report"] = str(report)
        state.save()
        try:
            return _faces_step(a, ui, link, state, cfg)
        except (BusProblem, LinkError) as err:
            ui.say(f"\n  STOP: {err}")
            return EXIT_BUS
    finally:
        link.close()


def _fit_or_remeasure(link: RobotLink, ui: Prompter, state: State) -> list[SpoolFit]:
    """The spool fits; while some are refused, offer to measure only those spools again (their
    earlier lengths are kept in the progress file under ``replaced``)."""
    while True:
        fits = fit_all(state)
        bad = [m for m, f in enumerate(fits) if not f.ok]
        if not bad:
            return fits
        ui.say("\n  The spool model does not fit on modules " + _module_list(bad) + ":")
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


def _faces_step(
    a: argparse.Namespace, ui: Prompter, link: RobotLink, state: State, cfg: Any
) -> int:
    """Step 6 (or nothing with ``--faces 0``); the run is complete when it returns EXIT_OK."""
    if a.faces:
        from onboard.bundle import resolve_bundle

        base = resolve_bundle(a.bundle or cfg.files.bundle)
        out = Path(a.out)
        order = face_order(a.faces)
        if any(str(f) not in state.data.get("faces", {}) for f in order):
            # one known shape for every recording: each cable at the middle of its range
            from onboard.bundle import load_bundle
            from onboard.constants import REST_MAX_B, REST_MIN_B
            from onboard.errors import BundleError

            try:
                b = load_bundle(base).bar_length_m
            except BundleError as err:
                ui.say(f"  STOP: {err}")
                return EXIT_USAGE
            rest = 0.5 * (REST_MIN_B + REST_MAX_B) * b
            spools = parse_calibration(out.read_text(), str(out)).spools
            ui.say(f"  setting every cable to {rest:.3f} m (the middle of its range) ...")
            link.move_to(spools.angle(np.full(N_SPOOLS, rest)))
        recorded = record_faces(link, ui, state, order, a.face_seconds)
        dest = Path(a.bundle_out) if a.bundle_out else out.with_name(out.stem + "-bundle")
        ui.say(f"  retraining the classifier of {base} ...")
        problems, rep = retrain_bundle(base, dest, recorded, state.data.get("robot", ""))
        report = Path(state.data["steps"].get("report", Path(a.report) / "report.md"))
        if report.is_file():  # (re)place the step's section
            before = report.read_text().split(FACES_SECTION)[0].rstrip("\n") + "\n"
            report.write_text(before + faces_report(rep, problems, dest))
        if rep:
            ui.say(
                f"  module mounting found: {min(rep['mount_angle_deg']):.0f}-"
                f"{max(rep['mount_angle_deg']):.0f} deg from the design; the shipped classifier "
                f"recognised {100 * rep['base_accuracy_on_recorded']:.0f} % of the recorded "
                f"samples, the retrained rows {100 * rep['turned_rows_accuracy_on_recorded']:.0f} %"
            )
        if problems:
            ui.say("  REFUSED to write a bundle (the calibration file is written):")
            for pr in problems:
                ui.say(f"    - {pr}")
            # what to record again when the wizard is run again: the faces recorded elsewhere;
            # every face when the fit blames a module or the data as a whole (fix it first); the
            # skipped ones when too few were recorded; nothing when the fit did not run
            faces = state.data.setdefault("faces", {})
            if rep:
                again = rep.get("bad_faces") or [int(f) for f in faces]
            else:
                again = [int(f) for f, v in faces.items() if v is None]
            for f in again:
                faces.pop(str(f), None)
            state.save()
            if again:
                ui.say(f"  run the wizard again to record faces {_module_list(sorted(again))}")
            return EXIT_REFUSED
        # the mountings also go into the calibration file: the service's fusion (per-bar gravity
        # and angular velocity for the policy's observation) reads the modules as mounted
        rot = rotvecs_to_matrices(np.array(rep["imu_rotvec_rad"]))
        text = with_imu_rotation(out.read_text(), rot)
        parse_calibration(text, str(out))
        out.write_text(text)
        ui.say(f"  wrote {dest}: point the service's [files] bundle at it")
        ui.say(f"  added each module's IMU mounting to {out}")
    state.path.unlink(missing_ok=True)  # done: a new run starts afresh
    return EXIT_OK


if __name__ == "__main__":
    raise SystemExit(main())
