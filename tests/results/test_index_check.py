"""The results store, index and check (``toolchain.store``, ``.index``, ``.check``) on a store of
their own, built here from short evaluations; and the quick check of every registry bundle
against its committed row (the full check over the index: ``python -m toolchain results check``)."""

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from tests import shipped
from toolchain import check, index, store
from toolchain.cli import main

pytest.importorskip("dartpy")


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory):
    """A store with one 2-trial, 6 s QuickStep evaluation made now."""
    root = tmp_path_factory.mktemp("store")
    out = root / "eval" / "qs"
    argv = ["eval", "--quickstep", shipped.quickstep_json(), "--train-system", "normal",
            "--trials", "2", "--seconds", "6", "--no-progress", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    return root


def _with_more_hits(tiny_store, tmp_path, trial, hits):
    """A copy of the tiny store in ``tmp_path`` whose committed row claims ``hits`` more on
    ``trial``: the copy, the path of its results.json and what that now holds."""
    root = tmp_path / "s"
    shutil.copytree(tiny_store, root)
    f = root / "eval" / "qs" / "results.json"
    doc = json.loads(f.read_text())
    doc["per_trial"][trial]["hits"] += hits
    f.write_text(json.dumps(doc))
    return root, f, doc


def test_an_evaluation_keeps_its_tracks_compactly_and_records_what_made_it(tiny_store):
    folder = tiny_store / "eval" / "qs"
    doc = json.loads((folder / "results.json").read_text())
    assert all("track_xy" not in t for t in doc["per_trial"])
    tracks = store.read_tracks(folder)
    assert len(tracks) == 2 and all(t.shape[1] == 2 and len(t) > 5 for t in tracks)
    assert set(doc["provenance"]["fingerprint"]) == {
        "sim",
        "terrain",
        "start",
        "task",
        "controller",
    }
    # an evaluation written before tracks.npz: the track from results.json
    old = tiny_store / "old"
    old.mkdir()
    doc2 = {**doc, "per_trial": [{**t, "track_xy": tr.tolist()} for t, tr in zip(doc["per_trial"], tracks, strict=True)]}  # fmt: skip
    (old / "results.json").write_text(json.dumps(doc2))
    for a, b in zip(store.read_tracks(old), tracks, strict=True):
        assert np.allclose(a, b)


def test_the_store_resolves_run_and_quickstep_names_and_says_what_is_missing(tmp_path):
    run = tmp_path / "train" / "r1"
    run.mkdir(parents=True)
    (run / "checkpoint.pt").write_bytes(b"x")
    (run / "policy-007.onnx").write_bytes(b"x")
    (tmp_path / "quickstep").mkdir()
    (tmp_path / "quickstep" / "n.json").write_text("{}")
    assert store.resolve("run:r1", tmp_path) == run / "checkpoint.pt"
    assert store.resolve("run:r1@7", tmp_path) == run / "policy-007.onnx"
    assert store.resolve("quickstep:n", tmp_path) == tmp_path / "quickstep" / "n.json"
    assert store.resolve("some/file.onnx", tmp_path).as_posix() == "some/file.onnx"
    for ref, why in [("run:r1@8", "does not exist"), ("run:../x", "use letters"),
                     ("run:r1@x", "run:ID@ITERATION"), ("quickstep:m", "does not exist")]:  # fmt: skip
        with pytest.raises(store.StoreError, match=why):
            store.resolve(ref, tmp_path)
    assert store.cli_path("r1", "run", tmp_path) == run


def test_the_index_has_a_row_per_evaluation_whose_status_comes_from_its_check(tiny_store, tmp_path):
    root = tmp_path / "s"
    shutil.copytree(tiny_store, root)
    (row,) = [r for r in index.build(root) if r.id == "eval/qs"]
    assert (row.status, row.train_test, row.terrain, row.trials) == (
        "unchecked",
        "normal→normal",
        "flat",
        2,
    )
    assert row.seeds == "standard 1000000+2" and row.commit and row.command.startswith("python -m")
    o = check.check("eval/qs", results=root, run=main)
    assert o.status == "reproduced", o.note
    check.record(o, root)
    index.write(index.build(root), root)
    (row,) = [r for r in index.read(root) if r.id == "eval/qs"]
    assert row.status == "reproduced" and "same fingerprint" in row.note
    assert index.select(index.read(root), terrain="rough") == []
    two = [row, dataclasses.replace(row, id="eval/qs-long")]
    assert index.select(two, "eval/qs") == [row]  # an exact id: that row alone
    assert len(index.select(two, "eval/q")) == 2  # else every row that has the text
    assert "eval/qs" in index.format_table(index.read(root))
    # a regenerated results.json is unchecked until it is checked again
    f = root / "eval" / "qs" / "results.json"
    f.write_text(f.read_text() + " ")
    assert [r.status for r in index.build(root) if r.id == "eval/qs"] == ["unchecked"]


def test_the_check_finds_a_changed_trial_and_a_command_that_no_longer_runs(tiny_store, tmp_path):
    root, f, doc = _with_more_hits(tiny_store, tmp_path, 1, 3)
    o = check.check("eval/qs", results=root, run=main)
    assert o.status == "stale" and f"seed {doc['seeds'][1]}: hits" in o.note, o.note
    # the quick check compares tracks, so the changed hit count goes unseen; a moved track not
    tr = store.read_tracks(root / "eval" / "qs")
    assert check.check("eval/qs", seconds=3, results=root, run=main).status == "reproduced"
    tr[0][3:] += 0.05
    store.write_tracks(root / "eval" / "qs", doc["seeds"], tr)
    o = check.check("eval/qs", seconds=3, results=root, run=main)
    assert o.status == "stale" and "from point 3" in o.note, o.note
    doc["command"] = doc["command"].replace("--quickstep", "--quickstep-file")
    f.write_text(json.dumps(doc))
    o = check.check("eval/qs", results=root, run=main)
    assert o.status == "cannot-run" and "unrecognized arguments" in o.note, o.note


def test_compare_pairs_two_evaluations_on_their_shared_seeds(tiny_store, tmp_path):
    root = tmp_path / "s"
    shutil.copytree(tiny_store, root / "eval" / "b", dirs_exist_ok=True)
    shutil.copytree(tiny_store / "eval" / "qs", root / "eval" / "a")
    shutil.copytree(tiny_store / "eval" / "qs", root / "eval" / "c")
    f = root / "eval" / "c" / "results.json"
    doc = json.loads(f.read_text())
    doc["per_trial"][0]["hits"] += 2
    doc["summary"]["hits"]["mean"] += 1.0
    f.write_text(json.dumps(doc))
    text = index.compare("eval/a", "eval/c", root)
    assert (
        "paired on 2 shared seeds: 1 with the same hits and misses, mean hit difference +1.00"
        in text
    )
    assert "Δ +1.00" in text
    with pytest.raises(FileNotFoundError, match="no evaluation"):
        index.compare("eval/a", "eval/zz", root)


@pytest.mark.parametrize("name", sorted(shipped.load_registry_names()))
def test_every_registry_bundle_reproduces_the_start_of_its_row(name):
    """``toolchain eval --bundle NAME`` on the first trial of its registry row, 10 s, against the
    committed track (the full check, 8 trials × the row's length: ``results check --bundles``)."""
    from onboard.registry import load_registry

    e = load_registry(shipped.MODELS / "registry.toml")[name]
    o = check.check(e.row, trials=1, seconds=10, bundle=str(shipped.bundle(name)), run=main)
    assert o.status == "reproduced", o.note


def test_an_old_command_is_read_again_as_it_ran():
    """Commands recorded before quoting (a ``--name`` with spaces) and with absolute paths of the
    machine that ran them still give the trials they ran."""
    notes: list[str] = []
    cmd = (
        "python -m toolchain eval --run /some/machine/toolchain/store.py --name Ascent it11 "
        "--train-system fast --trials 64 --seconds 100 --no-progress --out /elsewhere/x"
    )
    argv = check.rerun_argv(cmd, [4_000_000], 2, 10.0, store.ROOT / "o", None, notes)
    assert argv[:7] == ["eval", "--run", "toolchain/store.py", "--name", "Ascent it11",
                        "--train-system", "fast"]  # fmt: skip
    assert argv[7:] == ["--seed-base", "4000000", "--trials", "2", "--seconds", "10",
                        "--no-progress", "--out", str(store.ROOT / "o")]  # fmt: skip
    assert notes == ["/some/machine/toolchain/store.py read as toolchain/store.py"]
    bundled = check.rerun_argv(cmd, [1], 1, 5.0, store.ROOT / "o", "gps-sync-flat-normal", [])
    assert (
        "--run" not in bundled and bundled[bundled.index("--bundle") + 1] == "gps-sync-flat-normal"
    )
    with pytest.raises(check.CannotRun, match="not a `toolchain eval`"):
        check.eval_argv("python -m sim.hil --seconds 3")


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(shipped.load_registry_names()))
def test_every_registry_bundle_reproduces_its_row_on_8_trials(name):
    """The full version: 8 trials of the row's length, trial for trial (``results check
    --bundles --trials 8``; measured 2026-12-22: all five reproduce)."""
    from onboard.registry import load_registry

    e = load_registry(shipped.MODELS / "registry.toml")[name]
    o = check.check(e.row, trials=8, bundle=str(shipped.bundle(name)), run=main)
    assert o.status == "reproduced", o.note


def test_a_stale_row_is_regenerated_in_its_own_folder_and_then_reproduces(tiny_store, tmp_path):
    root, f, doc = _with_more_hits(tiny_store, tmp_path, 0, 5)
    assert check.check("eval/qs", results=root, run=main).status == "stale"
    assert check.regenerate("eval/qs", results=root, run=main) == 0
    again = json.loads(f.read_text())
    assert again["per_trial"][0]["hits"] == doc["per_trial"][0]["hits"] - 5
    assert again["trials"] == 2 and again["seconds"] == 6.0
    assert check.check("eval/qs", results=root, run=main).status == "reproduced"


def test_the_controller_fingerprint_follows_the_bytes_of_the_files_a_spec_names(tmp_path):
    from onboard.robot.stall import StallRule
    from toolchain.controllers import BundlePolicy, OnnxPolicy, QuickStepFile, WithStall
    from toolchain.fingerprint import controller_fingerprint

    policy = tmp_path / "p.onnx"
    policy.write_bytes(b"one")
    bundle = tmp_path / "b"
    shutil.copytree(shipped.bundle("gps-sync-flat-normal"), bundle)
    specs = [OnnxPolicy(b"one"), QuickStepFile(str(policy)), BundlePolicy(str(bundle)),
             WithStall(StallRule(3.0, 1.5, 45.0), BundlePolicy(str(bundle)))]  # fmt: skip
    before = [controller_fingerprint(s) for s in specs]
    assert len(set(before)) == 4 and before == [controller_fingerprint(s) for s in specs]
    policy.write_bytes(b"two")
    (bundle / "manifest.json").write_text((bundle / "manifest.json").read_text() + " ")
    after = [controller_fingerprint(s) for s in specs]
    assert after[0] == before[0] and all(a != b for a, b in zip(after[1:], before[1:], strict=True))


def test_the_specs_of_committed_commands_fingerprint_as_their_rows_recorded():
    """The controller specs hash in the ``(kind, payload)`` form the committed rows were
    fingerprinted with: ``toolchain eval``'s options, parsed from a committed row's command,
    give the fingerprint the row records (for the shipped bundles, on the true state and on
    onboard sensing; the planner around a run's policy), and a stall rule or a planner around a
    spec changes it."""
    import shlex

    from toolchain.cli import HANDLERS, controller_spec
    from toolchain.cli_args import build_parser
    from toolchain.fingerprint import controller_fingerprint

    parser = build_parser(HANDLERS)
    specs, argvs = [], []
    rows = ("rough-flat-normal-bundle", "gps-flat-normal-p2-onboard", "rough-quickstep-normal",
            "oracle-rough44-p8")  # fmt: skip
    for row in rows:
        doc = json.loads((store.RESULTS / "eval" / row / "results.json").read_text())
        argvs.append(shlex.split(doc["command"])[3:])  # after "python -m toolchain"
        specs.append(controller_spec(parser.parse_args(argvs[-1])))
        assert controller_fingerprint(specs[-1]) == doc["provenance"]["fingerprint"]["controller"]
    wrapped = [
        ["--stall-kick", "3,1.5,45"],
        ["--planner", "4"],
    ]
    prints = {
        controller_fingerprint(controller_spec(parser.parse_args(argvs[0] + w))) for w in wrapped
    }
    assert len(prints | {controller_fingerprint(specs[0])}) == 3


def test_an_old_command_finds_its_run_under_the_name_it_was_committed_as(tmp_path):
    """``runs/NAME`` of an old command is the store's run whose config says it was trained there
    (not the same-named run); ``--average N`` of a run whose iterations were not committed runs on
    the committed ``policy-average-N.onnx``."""
    for run, out in [("kept-as", "runs/trained"), ("trained", "runs/other")]:
        d = tmp_path / "train" / run
        d.mkdir(parents=True)
        (d / "config.toml").write_text(
            f"# about it\n# python -m toolchain train --config c.toml --out {out}\nsystem = 'normal'\n"
        )
    assert store.trained_as(tmp_path) == {"trained": "kept-as", "other": "trained"}
    run = store.run_dir("kept-as", tmp_path)
    (run / "policy-average-3.onnx").write_bytes(b"x")
    from toolchain.runs import RunError, run_policy

    assert run_policy(run, None, 3) == (b"x", {"system": "normal"})  # the committed average
    for it, n in [(5, 3), (None, 2)]:  # another iteration, another count: not that file
        with pytest.raises(RunError):
            run_policy(run, it, n)


def test_a_command_run_again_names_the_store_by_its_names_not_by_paths():
    """The store's run and QuickStep folders, however an old command spelled them (absolute,
    another machine's checkout, relative), become the run id and the search's name."""
    runs = sorted(p.name for p in store.RESULTS.joinpath("train").iterdir() if p.is_dir())
    qs = sorted(p.stem for p in store.RESULTS.joinpath("quickstep").glob("*.json"))
    notes: list[str] = []
    old = "results"  # as old commands spelled the store (the test builds them)
    for spelled in (f"/elsewhere/main/{old}/train/{runs[0]}", f"{old}/train/{runs[0]}",
                    str(store.RESULTS / "train" / runs[0])):  # fmt: skip
        assert check._store_name("--run", check._located(spelled, notes)) == runs[0]
    assert check._store_name("--quickstep", f"{old}/quickstep/{qs[0]}.json") == qs[0]
    assert check._store_name("--policy", f"{old}/train/{runs[0]}/policy.onnx").endswith(".onnx")
    argv = check.rerun_argv(
        f"python -m toolchain eval --run /x/{old}/train/{runs[0]} --quickstep "
        f"{old}/quickstep/{qs[0]}.json --out {old}/eval/y", [1000000], 2, 6.0,
        Path("/tmp/o"), None, notes,
    )  # fmt: skip
    assert argv[:5] == ["eval", "--run", runs[0], "--quickstep", qs[0]]
    assert not any(f"{old}/" in a for a in argv)


def test_a_row_whose_inputs_were_replaced_is_cannot_run_with_its_why_and_not_rerun(
    tiny_store, tmp_path
):
    root = tmp_path / "s"
    shutil.copytree(tiny_store, root)
    (root / "replaced-inputs.toml").write_text(
        '["eval/qs"]\nwhy = "its policy was trained further in the same folder"\n'
    )
    o = check.check("eval/qs", results=root, run=main)
    assert o.status == "cannot-run" and "trained further" in o.note and o.argv == []
