"""Issue 45, finding 7: the simulated robot waiting for a wizard or service that is not
commanding (a person reading a prompt) says so once a gap, not every period."""

from __future__ import annotations

import logging

import numpy as np
import pytest

pytest.importorskip("dartpy")


def test_a_gap_in_the_motor_commands_is_said_once_and_again_only_after_they_come_back(caplog):
    import can

    from onboard.bus.commander import Commander
    from onboard.spool import SpoolParams
    from sim.technician import robot_on_bench

    channel = f"gaps-{id(caplog)}"
    robot_bus = can.Bus(interface="virtual", channel=channel)
    commander_bus = can.Bus(interface="virtual", channel=channel)
    try:
        robot = robot_on_bench(SpoolParams.nominal(), np.full(24, 0.05))(robot_bus)
        robot.command_timeout_s = 0.05
        with caplog.at_level(logging.INFO, logger="sim.hardware.robot_bus"):
            for _ in range(6):  # six periods without commands: one warning
                robot.receive(lockstep=True)
            said = [r for r in caplog.records if "no motor commands" in r.getMessage()]
            assert len(said) == 1 and robot.command_gaps == 1
            for msg in Commander().motor_cmds(np.zeros(24), np.ones(24, bool), 0):
                commander_bus.send(msg)
            robot.receive(lockstep=True)
            assert any("motor commands again" in r.getMessage() for r in caplog.records)
            for _ in range(3):
                robot.receive(lockstep=True)
            said = [r for r in caplog.records if "no motor commands" in r.getMessage()]
            assert len(said) == 2 and robot.command_gaps == 2
    finally:
        robot_bus.shutdown()
        commander_bus.shutdown()


def test_by_hand_prints_a_wizard_command_that_runs_and_answers_the_rule_and_the_faces(tmp_path):
    """The bench robot for a person at the wizard: the printed command parses as printed, a module
    number reads the rule, ``face N`` rolls the robot (once a commander's heartbeat started it:
    here one INIT heartbeat stands in for the wizard's), bad input is answered, not a crash."""
    import os
    import re
    import shlex
    import subprocess
    import sys

    from onboard.bus.commander import Commander
    from onboard.bus.tcphub import TcpHubBus

    proc = subprocess.Popen(
        [sys.executable, "-m", "sim.technician", "--by-hand", "--out", str(tmp_path)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert proc.stdout is not None and proc.stdin is not None
    head = "".join(proc.stdout.readline() for _ in range(5))  # what it prints before reading
    port = re.search(r"TCP hub at port (\d+)", head)
    assert port, head
    wizard = TcpHubBus(channel=int(port.group(1)))
    try:
        wizard.send(Commander().announce())
        out, err = proc.communicate("3\nx\nface 2\nface 30\nq\n", timeout=120)
    finally:
        wizard.shutdown()
    assert proc.returncode == 0, err
    m = re.search(r"^  (\S+ -m calibration .*)$", head, re.M)
    assert m, head
    length = re.search(r"^m3: (\d+\.\d) mm$", out, re.M)
    assert length and 300 < float(length.group(1)) < 2500, out
    assert "robot rolled onto face 2" in out and "faces are 0..19" in out, out
    assert "a module number 0-23" in out  # the 'x'
    # the printed wizard command parses as printed (its files exist, its flags are the wizard's)
    env = dict(os.environ, SUPERBALL_PARSE_ONLY="1")
    w = subprocess.run(shlex.split(m.group(1)), env=env, capture_output=True, text=True, timeout=60)
    assert w.returncode == 0, w.stderr
