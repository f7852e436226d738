"""Issue 21: the calibration wizard runs beside the robot. Its step 6 (retraining the classifier
and writing a bundle) needs only the onboard core and onnx: none of torch, dartpy, numba or
scikit-learn is imported, so a missing toolchain cannot stop it after every face is recorded."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

CODE = f"""
import json, sys
import numpy as np
from pathlib import Path
from calibration.faces_step import retrain_bundle
from onboard.bundle import load_bundle
from onboard.bundle_writer import knn_rows

base = Path({str(ROOT / "models" / "gps-sync-flat-normal")!r})
blob = (base / "classifier.onnx").read_bytes()
rows, labels, k = knn_rows(blob)
recorded = {{int(f): rows[labels == f][:40] for f in np.unique(labels)[:6]}}
problems, report = retrain_bundle(base, Path(sys.argv[1]), recorded, "test robot")
heavy = sorted(m for m in ("torch", "dartpy", "numba", "sklearn", "toolchain", "sim") if m in sys.modules)
print(json.dumps({{"problems": problems, "heavy": heavy}}))
"""


def test_step_6_imports_no_training_toolchain(tmp_path):
    r = subprocess.run(
        [sys.executable, "-c", CODE, str(tmp_path / "bundle")],
        capture_output=True, text=True, cwd=ROOT, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["heavy"] == [], out
    assert out["problems"] == [], out["problems"]
    assert (tmp_path / "bundle" / "manifest.json").exists()


def test_the_retrained_bundle_keeps_the_base_bundles_rules(tmp_path):
    """A bundle retrained for a robot flies the base policy as the base did: its controller,
    training system and terrain, frame rule and stall rule (the Ascent bundle has one)."""
    import numpy as np

    from calibration.faces_step import retrain_bundle
    from onboard.bundle import load_bundle
    from onboard.bundle_writer import knn_rows

    base_dir = ROOT / "models" / "gps-sync-ascent-fast"
    base = load_bundle(base_dir)
    rows, labels, _ = knn_rows((base_dir / base.info.classifier_file).read_bytes())
    recorded = {int(f): rows[labels == f][:40] for f in np.unique(labels)[:6]}
    problems, _ = retrain_bundle(base_dir, tmp_path / "b", recorded, "test robot")
    assert problems == []
    new = load_bundle(tmp_path / "b")
    assert new.info.stall is not None and new.info.stall == base.info.stall
    for k in ("controller", "system", "terrain", "selection", "bar_length_m", "policy_file"):
        assert getattr(new.info, k) == getattr(base.info, k), k
    assert (tmp_path / "b" / new.info.policy_file).read_bytes() == (
        base_dir / base.info.policy_file
    ).read_bytes()
