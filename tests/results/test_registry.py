"""The model registry (``models/registry.toml``): every shipped bundle is in it with the sha256
of its files, its row is an evaluation of the store, the service loads it, and (``slow``) it flies
the simulated robot over the simulated bus for 10 s."""

import json
import time

import pytest

from onboard.registry import FILES, Entry, RegistryError, load_registry, verify
from tests.shipped import MODELS

REG = load_registry(MODELS / "registry.toml")


def test_every_bundle_in_models_is_registered_with_the_sha256_of_its_files():
    folders = {p.parent.name for p in MODELS.glob("*/manifest.json")}
    assert folders == set(REG), "models/ and models/registry.toml name other bundles"
    for name, e in REG.items():
        assert verify(e, MODELS / name) == [], name


def test_a_registry_entry_names_its_files_its_row_among_its_evaluations_and_a_commit():
    from toolchain.store import RESULTS, RESULTS_JSON

    for name, e in REG.items():
        assert len(e.commit) == 40 and set(e.commit) <= set("0123456789abcdef"), name
        for id_ in e.evaluations:
            assert (RESULTS / id_ / RESULTS_JSON).is_file(), f"{name}: no evaluation {id_}"


def test_a_changed_file_or_a_malformed_entry_is_reported(tmp_path):
    import shutil

    src = MODELS / "quickstep-flat-normal"
    dst = tmp_path / "quickstep-flat-normal"
    shutil.copytree(src, dst)
    (dst / "policy.onnx").write_bytes(b"\0" + (dst / "policy.onnx").read_bytes())
    problems = verify(REG["quickstep-flat-normal"], dst)
    assert len(problems) == 1 and "policy.onnx" in problems[0]
    good = {"description": "d", "source": "s", "row": "eval/a", "evaluations": ["eval/a"],
            "commit": "0" * 40, "sha256": dict.fromkeys(FILES, "0" * 64)}  # fmt: skip
    assert Entry.parse("x", good).row == "eval/a"
    for bad, why in [
        ({**good, "row": "eval/b"}, "one of 'evaluations'"),
        ({k: v for k, v in good.items() if k != "commit"}, "missing"),
        ({**good, "sha256": {"policy.onnx": "0"}}, "exactly"),
        ({**good, "extra": 1}, "unknown"),
    ]:
        with pytest.raises(RegistryError, match=why):
            Entry.parse("x", bad)
    (tmp_path / "registry.toml").write_text("[x\n")
    with pytest.raises(RegistryError, match="registry.toml"):
        load_registry(tmp_path / "registry.toml")


@pytest.mark.parametrize("name", sorted(REG))
def test_the_service_loads_every_registered_bundle(tmp_path, name):
    from onboard.config import parse_config
    from onboard.service import Service

    svc = Service(
        parse_config(
            f'[bus]\ninterface = "virtual"\nchannel = "reg-{time.monotonic_ns()}"\n'
            f'[files]\nbundle = "{MODELS / name}"\n[telemetry]\ndir = "{tmp_path}"\n'
        )
    )
    svc._load_files()
    assert svc.bundle is not None and not svc.file_faults, svc.file_faults


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(REG))
def test_every_registered_bundle_flies_the_simulated_robot_for_10_s(tmp_path, name):
    """The service as its own process, over the TCP bus, on the system the bundle was trained
    for; measured 2026-12-22 (docs/results.md): every bundle rolls."""
    from sim.hil import run_hil

    system = json.loads((MODELS / name / "manifest.json").read_text())["training"]["system"]
    r = run_hil(seconds=10, bundle=str(MODELS / name), system_name=system, out_dir=tmp_path)
    print(name, system, r.line())
    assert r.ticks >= 90 and r.speed_cm_s > 3.0, r.line()
