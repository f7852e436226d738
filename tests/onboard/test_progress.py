"""Issue 45, finding 6: long commands say how far they are (``onboard.cli.Progress``), on stderr."""

from __future__ import annotations

import io

from onboard.cli import Progress


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_writes_a_line_a_tenth_to_a_log_and_redraws_one_line_on_a_terminal():
    log = io.StringIO()
    p = Progress("job", 100, " s", stream=log)
    for i in range(101):
        p.update(i)
    p.stage("next part")
    lines = log.getvalue().splitlines()
    assert len(lines) == 12 and lines[0].startswith("job: 0/100 s (0 %")
    assert lines[-2].startswith("job: 100/100 s (100 %") and lines[-1] == "job: next part"
    tty = _Tty()
    p = Progress("job", 10, stream=tty)
    for i in range(11):
        p.update(i)
    p.close()
    text = tty.getvalue()
    assert (
        text.startswith("\rjob: 0.0/10.0")
        and "job: 10.0/10.0 (100 %" in text
        and text.endswith("\n")
    )
    assert text.count("\n") == 1  # one line, redrawn
    off = io.StringIO()
    q = Progress("job", 10, enabled=False, stream=off)
    q.update(5)
    q.stage("x")
    assert off.getvalue() == ""
