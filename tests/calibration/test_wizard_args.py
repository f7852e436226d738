"""Issue 45, finding 7: the wizard's output paths are checked when its arguments are parsed, not
after the technician has answered every question: a missing folder is made, a path it cannot
write is one line (exit 2) before anything is asked."""

from __future__ import annotations

import pytest

from calibration.wizard import _parser


def test_a_missing_out_folder_is_made_when_the_arguments_are_parsed(tmp_path):
    a = _parser().parse_args(
        [
            "--out",
            str(tmp_path / "robot1" / "calibration.toml"),
            "--report",
            str(tmp_path / "robot1" / "report"),
            "--bundle-out",
            str(tmp_path / "b" / "bundle"),
        ]  # fmt: skip
    )
    assert (tmp_path / "robot1").is_dir() and (tmp_path / "robot1" / "report").is_dir()
    assert (tmp_path / "b").is_dir() and not (tmp_path / "b" / "bundle").exists()
    assert a.out == tmp_path / "robot1" / "calibration.toml"


@pytest.mark.parametrize("where", ["folder", "under-a-file"])
def test_an_out_it_cannot_write_is_refused_in_one_line_before_any_question(tmp_path, capsys, where):
    (tmp_path / "f").write_text("")
    out = tmp_path if where == "folder" else tmp_path / "f" / "calibration.toml"
    with pytest.raises(SystemExit) as e:
        _parser().parse_args(["--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and len(err.splitlines()) == 1 and "--out" in err, err
