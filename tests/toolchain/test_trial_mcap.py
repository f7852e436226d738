"""``toolchain eval --mcap DIR`` (issue 45, telemetry: "`toolchain eval`/`sim.render` write a
trial's MCAP with the terrain"): the first trials run again, recorded, as Foxglove scenes."""

from __future__ import annotations

import pytest

pytest.importorskip("foxglove")
mcap_reader = pytest.importorskip("mcap.reader")

from tests.foxglove_decode import message_class as _scene_class  # noqa: E402


def test_eval_writes_its_first_trials_as_mcap_on_their_terrain(tmp_path, capsys):
    import json

    from toolchain.cli import main

    args = ["eval", "--bundle", "quickstep-flat-normal", "--terrain", "rough", "--trials", "2",
            "--seconds", "2", "--workers", "1", "--no-progress", "--out", str(tmp_path / "ev"),
            "--mcap", str(tmp_path / "mcap"), "--mcap-trials", "2"]  # fmt: skip
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert printed.count("as evaluated") == 2, printed  # the re-runs reached what was evaluated
    from toolchain.store import read_tracks

    seeds = json.loads((tmp_path / "ev" / "results.json").read_text())["seeds"]
    for seed, track in zip(seeds, read_tracks(tmp_path / "ev"), strict=True):
        with open(tmp_path / "mcap" / f"trial-{seed}.mcap", "rb") as f:
            reader = mcap_reader.make_reader(f)
            summary = reader.get_summary()
            (ch,) = summary.channels.values()
            SceneUpdate = _scene_class(summary.schemas[ch.schema_id])
            scenes = [SceneUpdate.FromString(m.data) for _, _, m in reader.iter_messages()]
        assert "terrain" in {e.id for e in scenes[0].entities}  # the ground first
        robots = scenes[1:]
        assert len(robots) == 21  # 2 s at 10 Hz: the reset and every control step
        for s in robots:
            ent = {e.id: e for e in s.entities}
            assert len(ent["bars"].lines[0].points) == 12
            assert len(ent["cables"].lines[0].colors) == 48 and "bottom_face" in ent
        # the first scene is the evaluated trial's start: its CoM on the track's first point
        start = {e.id: e for e in robots[0].entities}["bars"].lines[0].points
        com = [sum(p.x for p in start) / 12, sum(p.y for p in start) / 12]
        assert com == pytest.approx(track[0], abs=2e-3)  # the track is kept to the mm


def test_eval_mcap_without_the_telemetry_extra_is_one_line_before_any_trial(tmp_path, monkeypatch):
    import onboard.extras as extras
    from toolchain.cli import main

    real = extras.missing
    monkeypatch.setattr(extras, "missing", lambda mods: ["foxglove"] if "foxglove" in mods
                        else real(mods))  # fmt: skip
    with pytest.raises(extras.MissingExtraError, match="telemetry extra"):
        main(["eval", "--bundle", "quickstep-flat-normal", "--trials", "1", "--seconds", "1",
              "--out", str(tmp_path / "ev"), "--mcap", str(tmp_path / "m")])  # fmt: skip
    assert not (tmp_path / "ev" / "results.json").exists()
