import io

import pytest

from calibration.errors import NoAnswer
from calibration.prompts import Prompter, parse_number


def test_bad_answers_are_asked_again_with_the_reason():
    out = io.StringIO()
    ui = Prompter(stdin=io.StringIO("abc\n99999\n1234,5\n"), stdout=out)
    v = ui.ask("length.p0.r0.m03", "length in mm", parse_number(200, 2500, "mm"))
    assert v == 1234.5
    text = out.getvalue()
    assert "'abc' is not a number" in text
    assert "outside the plausible 200-2500 mm" in text
    assert text.count("(id length.p0.r0.m03)") == 3


def test_default_and_yes_no():
    ui = Prompter(stdin=io.StringIO("\nmaybe\nn\n"), stdout=io.StringIO())
    assert ui.yes("ready", "Ready?") is True  # empty line: the default
    assert ui.yes("resume", "Resume?") is False  # "maybe" re-asked, then n


def test_answers_file_mode_names_the_missing_or_bad_answer():
    ui = Prompter(answers={"a": "12"}, stdout=io.StringIO())
    assert ui.ask("a", "A", parse_number(0, 100, "mm")) == 12
    with pytest.raises(NoAnswer, match="'b'"):
        ui.ask("b", "B", parse_number(0, 100, "mm"))
    ui = Prompter(answers={"a": "x"}, stdout=io.StringIO())
    with pytest.raises(NoAnswer, match="not a number"):
        ui.ask("a", "A", parse_number(0, 100, "mm"))


def test_input_ending_is_an_interruption_not_a_crash():
    ui = Prompter(stdin=io.StringIO(""), stdout=io.StringIO())
    with pytest.raises(EOFError):
        ui.ask("a", "A", parse_number(0, 100, "mm"))


def test_ctrl_c_taken_by_another_thread_still_stops_a_prompt():
    """SIGINT can land on any thread (the bus thread, a BLAS thread); a prompt waiting for input
    must still raise KeyboardInterrupt. (Seen in CI: the wizard sat at a prompt after Ctrl-C.)"""
    import os
    import signal
    import threading
    import time

    from calibration.prompts import _readline

    r, w = os.pipe()
    stdin = os.fdopen(r)

    def other_thread():
        time.sleep(0.3)
        signal.pthread_kill(threading.get_ident(), signal.SIGINT)  # to this thread, not main
        time.sleep(3.0)
        os.write(w, b"too late\n")  # an uninterruptible read would return this instead

    # Python's own Ctrl-C handler, whatever this test process inherited (SIG_IGN in a background job)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        t = threading.Thread(target=other_thread, daemon=True)
        t.start()
        start = time.monotonic()
        with pytest.raises(KeyboardInterrupt):
            _readline(stdin)
        assert time.monotonic() - start < 2.0
        t.join()
    finally:
        signal.signal(signal.SIGINT, previous)
        stdin.close()
        os.close(w)
