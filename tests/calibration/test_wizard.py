"""The wizard end to end through its real prompts in a pseudo-terminal, against the bench robot
with every spool perturbed, answered by the simulated technician."""

import re

import numpy as np
import pytest

from calibration.faces import face_order
from onboard.bundle import load_bundle
from onboard.calibration_file import load_calibration
from sim.technician import perturbed_imus, perturbed_robot, run_wizard


def _errors(cal_path, truth):
    c = load_calibration(cal_path)
    return {
        n: np.abs(getattr(c.spools, n) / getattr(truth, n) - 1)
        for n in ("radius_m", "layer_m_per_rad", "length_at_zero_m")
    }


def test_wizard_calibrates_a_perturbed_robot_and_re_asks_bad_answers(tmp_path):
    spools, tau = perturbed_robot(7)
    mistakes = {"length.p0.r0.m03": ["abc", "99999"], "ready": ["maybe"]}
    order = face_order(7)
    rc, tech = run_wizard(
        tmp_path,
        spools,
        tau,
        repeats=2,
        mistakes=mistakes,
        faces=7,
        mount_error=perturbed_imus(7),
        technician={"disturb": {order[1]}, "skip_faces": {order[2]}},
    )
    text = "\n".join(tech.transcript)
    assert rc == 0, text[-2000:]
    # step 6: a bumped recording is retaken, a skipped face is left out, the bundle is valid
    assert "the robot moved while recording" in text
    assert text.count(f"(id face.{order[1]:02d})") == 2  # asked again, recorded again
    assert f"face {order[2]} skipped" in text
    manifest = load_bundle(tmp_path / "bundle").manifest
    from sim.technician import DEFAULT_BUNDLE

    base = load_bundle(DEFAULT_BUNDLE).manifest
    assert "selection" in base and manifest["selection"] == base["selection"]  # rule kept
    rep = manifest["classifier_report"]
    assert rep["faces_recorded"] == sorted(set(order) - {order[2]})
    assert rep["turned_rows_accuracy_on_recorded"] >= 0.95
    # the modules are clocked by any angle: the mounting found is far from the design
    assert max(rep["mount_angle_deg"]) > 90
    assert "## Bottom-triangle data" in (tmp_path / "report" / "report.md").read_text()
    # ... and written into the calibration file, for the service's fusion: R ~ err^T per module
    rot = load_calibration(tmp_path / "calibration.toml").imu_rotation
    left = np.einsum("mij,mjk->mik", rot, perturbed_imus(7))  # identity where the fit is exact
    off = np.degrees(np.arccos(np.clip((np.trace(left, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    # (about 4 deg: the fit's reference is the shipped rows' per-face mean, taken while rolling)
    assert np.median(off) < 6 and off.max() < 10, off.round(1)
    designed = np.degrees(
        np.arccos(np.clip((np.trace(perturbed_imus(7), axis1=1, axis2=2) - 1) / 2, -1, 1))
    )
    assert np.median(designed) > 30  # reading the modules as designed would be far off
    assert "added each module's IMU mounting" in text
    assert "'abc' is not a number" in text and "outside the plausible" in text
    assert "'maybe' is not yes or no" in text
    err = _errors(tmp_path / "calibration.toml", spools)
    assert err["radius_m"].max() < 0.02
    assert err["length_at_zero_m"].max() < 0.02
    assert np.median(err["layer_m_per_rad"]) < 0.05  # 6 points per spool: the noisy one
    assert (tmp_path / "report" / "report.md").exists()
    assert (tmp_path / "report" / "spool_fits.png").exists()
    assert not (tmp_path / "calibration.toml.state.json").exists()  # done: no resume pending


def test_a_robot_on_the_wrong_face_is_refused_with_the_face(tmp_path):
    spools, tau = perturbed_robot(7)
    order = face_order(5)
    rc, tech = run_wizard(
        tmp_path,
        spools,
        tau,
        repeats=2,
        faces=5,
        mount_error=perturbed_imus(7),
        technician={"wrong_faces": {order[3]: order[4]}},  # puts it on the next face too soon
    )
    text = "\n".join(tech.transcript)
    assert rc == 4, text[-2000:]
    assert f"face {order[3]}: the readings do not match the face" in text
    assert (tmp_path / "calibration.toml").exists()  # steps 2-5 stand
    assert not (tmp_path / "bundle").exists()
    # run again: it resumes at step 6, asks only for the face recorded elsewhere, then writes
    rc, tech = run_wizard(tmp_path, spools, tau, repeats=2, faces=5, mount_error=perturbed_imus(7))
    text = "\n".join(tech.transcript)
    assert rc == 0, text[-2000:]
    assert "steps 2-5 done before" in text and tech.answered == 0
    assert tech.placed == [order[3]]
    assert load_bundle(tmp_path / "bundle").manifest["classifier_report"]["bad_faces"] == []
    assert (tmp_path / "report" / "report.md").read_text().count("## Bottom-triangle data") == 1


def test_missing_module_stops_the_bus_check_with_a_clear_message(tmp_path):
    spools, tau = perturbed_robot(7)
    rc, tech = run_wizard(tmp_path, spools, tau, repeats=2, silent={5})
    text = "\n".join(tech.transcript)
    assert rc == 3, text[-2000:]
    assert "modules missing from the bus: 5." in text
    assert not (tmp_path / "calibration.toml").exists()


def test_interrupted_run_resumes_where_it_stopped(tmp_path):
    spools, tau = perturbed_robot(7)
    rc, tech = run_wizard(tmp_path, spools, tau, repeats=2, stop_after=30)
    assert rc == 130, "\n".join(tech.transcript)[-2000:]
    assert (tmp_path / "calibration.toml.state.json").exists()
    rc, tech = run_wizard(tmp_path, spools, tau, repeats=2, seed=1)
    text = "\n".join(tech.transcript)
    assert rc == 0, text[-2000:]
    assert "stopped after 30 lengths. Resume it?" in text
    assert tech.answered == 144 - 30  # only the missing ones were asked
    assert "Measurements: 144" in (tmp_path / "report" / "report.md").read_text()


def test_implausible_measurements_are_refused_with_the_reason(tmp_path):
    spools, tau = perturbed_robot(7)
    # the technician reads cable 9 against the wrong mark once: 25 mm off (close enough to the
    # nominal spool to pass the entry check), and declines to measure it again
    rc, tech = run_wizard(
        tmp_path,
        spools,
        tau,
        repeats=2,
        mistakes={"length.p1.r0.m09": ["__offset__25"], "remeasure.09": ["n"]},
    )
    text = "\n".join(tech.transcript)
    assert rc == 4, text[-2000:]
    assert "REFUSED" in text and "module 9: RMS residual" in text
    assert not (tmp_path / "calibration.toml").exists()
    assert "Refused" in (tmp_path / "report" / "report.md").read_text()


def test_a_refused_spool_is_measured_again_alone(tmp_path):
    """The same misread; Enter on the offer measures only module 9 again (its 6 lengths), and
    the calibration is written; the other 138 lengths stand."""
    spools, tau = perturbed_robot(7)
    rc, tech = run_wizard(
        tmp_path, spools, tau, repeats=2, mistakes={"length.p1.r0.m09": ["__offset__25"]}
    )
    text = "\n".join(tech.transcript)
    assert rc == 0, text[-2000:]
    assert "module 9: RMS residual" in text and "(id remeasure.09)" in text
    assert tech.answered == 144 + 6
    again = re.findall(r"\(id length\.p\d\.r\d\.m(\d\d)\)", text)[144:]
    assert again == ["09"] * 6, again
    err = _errors(tmp_path / "calibration.toml", spools)
    assert err["radius_m"][9] < 0.02 and err["length_at_zero_m"][9] < 0.02


def test_a_typo_is_caught_against_the_commanded_angle_and_undo_takes_back(tmp_path):
    """``1e3`` for a cable of about 1385 mm (plausible as a length, not at this spool angle) is
    refused at once with both numbers; a misread of module 4 that passed is taken back with
    ``undo`` at the next prompt and measured again; the fits then hold."""
    spools, tau = perturbed_robot(7)
    rc, tech = run_wizard(
        tmp_path,
        spools,
        tau,
        repeats=2,
        mistakes={
            "length.p0.r0.m03": ["1e3"],
            "length.p1.r0.m04": ["__offset__25"],
            "length.p1.r0.m05": ["undo"],
            # in round 2 module 7's own fit knows its length: a 25 mm misread is caught too
            "length.p0.r1.m07": ["__offset__25"],
        },
    )
    text = "\n".join(tech.transcript)
    assert rc == 0, text[-2000:]
    assert re.search(r"1000 mm is \d+ mm from the \d+ mm this spool should show", text), text[
        -3000:
    ]
    assert "took back module 04's" in text
    assert text.count("(id length.p1.r0.m04)") == 2
    assert text.count("(id length.p0.r1.m07)") == 2
    # refused between its two prompts, by about the misread (the fit's prediction and the
    # encoder's noise move it by a few mm; the noise drawn depends on how many 20 ms periods
    # pass while the technician answers, which is wall-clock time)
    first = text.index("(id length.p0.r1.m07)")
    between = text[first : text.index("(id length.p0.r1.m07)", first + 1)]
    off = re.search(r"(\d+) mm from the \d+ mm this spool should show", between)
    assert off and 20 <= int(off.group(1)) <= 30, between
    assert tech.answered == 144 + 2  # module 4 (taken back) and module 7 (refused) once more
    assert "REFUSED" not in text


def test_more_rounds_measure_only_the_imprecise_spools_until_the_tolerance(tmp_path):
    """Smoke version of the slow test below: a loose tolerance is reached in a few rounds."""
    spools, tau = perturbed_robot(7)
    rc, tech = run_wizard(
        tmp_path, spools, tau, repeats=2, layer_tolerance=0.065, mistakes={"more": ["y"]}
    )
    text = "\n".join(tech.transcript)
    assert rc == 0, text[-2000:]
    assert "After 2 rounds the layering term is known to within" in text
    assert "(id more)" in text
    assert "on every spool (3 standard errors" in text and ": enough" in text
    # the third round asked only the spools above the tolerance, not all 24 again
    third = set(re.findall(r"\(id length\.p\d\.r2\.m(\d\d)\)", text))
    assert 0 < len(third) < 24, third
    assert tech.answered > 144
    report = (tmp_path / "report" / "report.md").read_text()
    assert "kappa +- %" in report
    err = _errors(tmp_path / "calibration.toml", spools)
    assert err["layer_m_per_rad"].max() < 0.08


def test_enter_on_more_rounds_declines_them(tmp_path):
    """Enter takes the default, and the default is no: more rounds can take hours."""
    spools, tau = perturbed_robot(7)
    rc, tech = run_wizard(tmp_path, spools, tau, repeats=2, layer_tolerance=0.02)
    text = "\n".join(tech.transcript)
    assert rc == 0, text[-2000:]
    assert "above the 2.0 % tolerance. About" in text
    assert "Measure the layering further? (y/n) [n] (id more)" in text  # answered with Enter
    assert tech.answered == 144  # nothing more asked
    assert (tmp_path / "calibration.toml").exists()


@pytest.mark.slow
def test_full_wizard_recovers_every_spool_within_2_percent(tmp_path):
    """The issue's target, with the wizard's defaults: 4 rounds, then more rounds of the spools
    whose layering is not yet known to 2 % (3 standard errors)."""
    spools, tau = perturbed_robot(7)
    rc, tech = run_wizard(
        tmp_path, spools, tau, repeats=4, layer_tolerance=0.02, mistakes={"more": ["y"]}
    )
    assert rc == 0
    err = _errors(tmp_path / "calibration.toml", spools)
    assert err["radius_m"].max() < 0.02
    assert err["length_at_zero_m"].max() < 0.02
    # measured: 1.76 % worst, 0.50 % mean, 2,604 lengths (docs/calibration.md)
    assert err["layer_m_per_rad"].max() < 0.02
