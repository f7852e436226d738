"""Step 6 of the wizard: the bottom-triangle data. The robot is rolled onto faces, its
accelerometers recorded on each, and the bundle's classifier retrained for this robot's module
mounting (``calibration.faces``) and written as a new bundle (``onboard.bundle_writer``)."""

from __future__ import annotations

import argparse
import dataclasses
import logging
from pathlib import Path
from typing import Any

import numpy as np

from calibration.bus_check import module_list
from calibration.errors import EXIT_OK, EXIT_REFUSED, EXIT_USAGE, BusProblem
from calibration.faces import face_nodes, face_order
from calibration.link import RobotLink
from calibration.prompts import Prompter
from calibration.state import State
from onboard.calibration_file import parse_calibration, with_imu_rotation
from onboard.features import classifier_features
from onboard.robot.orientation import matrix_to_rotvec, rotvecs_to_matrices
from onboard.spool import N_SPOOLS

log = logging.getLogger("calibration")

STILL_GYRO_RAD_S = 0.2  # a face recording with any module turning faster is retaken
FACES_SECTION = "## Bottom-triangle data"  # report.md heading of step 6
MIN_TURNED_ACCURACY = 0.9  # of the recorded samples, by the shipped rows turned alone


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
                    f"sending IMU frames: {module_list(stale) or 'none'}"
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
    from onboard.bundle import load_bundle, run_onnx, run_onnx_each, sha256_file
    from onboard.errors import BundleError

    try:
        import onnx  # noqa: F401  (the bundle writer's one dependency: the "bundle" extra)
    except ImportError as err:
        return [
            f"writing a bundle needs onnx: the bundle extra, pip install -e '.[bundle]' in a checkout or the wheel's [bundle] ({err})"
        ], {}
    from onboard.bundle_writer import knn_graph, knn_predict, knn_rows, write_bundle

    if len(recorded) < 3:
        return [f"{len(recorded)} faces recorded; at least 3 are needed"], {}
    try:
        base = load_bundle(base_dir)
        blob = (base.path / base.info.classifier_file).read_bytes()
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
        "base_classifier_sha256": sha256_file(base.path / base.info.classifier_file),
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
        (base.path / base.info.policy_file).read_bytes(),
        new_blob,
        dataclasses.replace(
            base.info, policy_file="policy.onnx", classifier_file="classifier.onnx"
        ),
        evaluation=base.manifest.get("evaluation", {}),
        classifier_report=report,
        command=f"python -m calibration --bundle {base_dir} --bundle-out {out_dir}",
    )  # the policy's selection and stall rules go with it (base.info)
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


def faces_step(a: argparse.Namespace, ui: Prompter, link: RobotLink, state: State, cfg: Any) -> int:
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
                ui.say(f"  run the wizard again to record faces {module_list(sorted(again))}")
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
