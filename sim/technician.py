"""The simulated technician: ``python -m sim.technician`` (and the tests).

Runs the simulated robot's modules on the bench (``sim.hardware.robot_bus.RobotOnBus(bench=True)``, with
every spool's parameters and motor time constant perturbed) behind the TCP hub, starts the real
wizard (``python -m calibration``) in a pseudo-terminal, reads its prompts and answers them the
way a person would: lengths from the simulator's ground truth (the true rest length of the
spool's current angle) with measurement noise (steel rule: sigma 0.3 mm, read to 0.1 mm), yes to
"ready", and optional scripted mistakes (non-numeric and absurd answers) that the wizard must
re-ask.

``python -m sim.technician --by-hand`` is the same bench robot without the simulated technician:
it prints the wizard command to run in another terminal, and here you are the technician: type a
module number to read that cable's length with the rule, ``face N`` to roll the robot onto face N.
"""

from __future__ import annotations

import argparse
import os
import pty
import re
import select
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from onboard import cli
from onboard.bus.transport import BusConfig
from onboard.config import ControlConfig, ServiceConfig, to_toml
from onboard.spool import SpoolParams

STOP_GRACE_S = 20.0  # wall time a wizard gets to stop after Ctrl-C
DEFAULT_BUNDLE = Path(__file__).resolve().parent.parent / "models" / "quickstep-flat-normal"
PROMPT = re.compile(r"\(id ([\w.]+)\): $")
PROMPT_IN_LINE = re.compile(r"\(id ([\w.]+)\): (?=\S)")  # a prompt with other output after it
LENGTH_ID = re.compile(r"length\.p\d+\.r\d+\.m(\d+)")


@dataclass
class Technician:
    robot: Any  # RobotOnBus
    rng: np.random.Generator
    sigma_m: float = 0.0003
    # qid -> bad answers given first; "__offset__<mm>" answers a length misread by that much
    mistakes: dict[str, list[str]] = field(default_factory=dict)
    stop_after: int | None = None  # answer this many lengths, then "walk away" (interrupt)
    answered: int = 0
    transcript: list[str] = field(default_factory=list)
    placed: list[int] = field(default_factory=list)  # faces put on, in order
    skip_faces: set[int] = field(default_factory=set)  # answered "n"
    wrong_faces: dict[int, int] = field(default_factory=dict)  # asked face -> face it is put on
    disturb: set[int] = field(default_factory=set)  # faces whose first recording is bumped
    nudge_rad_s: float = 1.0

    def answer(self, qid: str) -> str | None:
        offset_m = 0.0
        if qid in self.mistakes and self.mistakes[qid]:
            bad = self.mistakes[qid].pop(0)
            if not bad.startswith("__offset__"):
                return bad
            offset_m = float(bad[len("__offset__") :]) / 1000.0  # a misread, plausible length
        m = LENGTH_ID.fullmatch(qid)
        if m:
            if self.stop_after is not None and self.answered >= self.stop_after:
                return None
            self.answered += 1
            k = int(m.group(1))
            true = float(self.robot.spools.rest_length(self.robot.theta)[k])
            return f"{round(1000 * (true + offset_m + self.rng.normal(scale=self.sigma_m)), 1)}"
        if qid.startswith("face."):
            face = int(qid.split(".")[1])
            if face in self.skip_faces:
                return "n"
            # asked again (after a bumped recording), the robot still lies there
            if face not in self.placed:
                self.placed.append(face)
                wrong = self.wrong_faces.get(face)
                put = face if wrong is None else wrong
                seed = 1000 + 10 * face + 1
                done = self.robot.call_soon(lambda r: r.place_on_face(put, seed))
                if not done.wait(60.0):
                    raise RuntimeError("the robot thread did not take the face placement")
                if face in self.disturb:  # bumps the robot while the wizard records
                    self.disturb.discard(face)
                    self.robot.call_soon(lambda r: r.nudge(self.nudge_rad_s), delay_s=1.0)
            return "y"
        return {"resume": "y", "ready": "y", "robot": "SBv2-sim"}.get(qid, "")


def robot_on_bench(
    spools: SpoolParams,
    tau_s: np.ndarray,
    silent: set[int] | None = None,
    seed: int = 0,
    mount_error: np.ndarray | None = None,
) -> Any:
    from sim.hardware.robot_bus import RobotOnBus
    from sim.physics import terrain as terrains
    from sim.physics.episode import Episode
    from sim.physics.params import SimConfig, system

    ep = Episode(
        SimConfig(system=system("normal")), terrains.flat(), spools=spools, mount_error=mount_error
    )
    ep.reset(seed)
    return lambda bus: RobotOnBus(
        ep, bus, silent=silent or set(), bench=True, motor_tau_s=tau_s, seed=seed
    )


def run_wizard(
    work: Path,
    spools: SpoolParams,
    tau_s: np.ndarray,
    *,
    repeats: int = 4,
    layer_tolerance: float = 0.0,
    max_repeats: int = 48,
    silent: set[int] | None = None,
    mistakes: dict[str, list[str]] | None = None,
    stop_after: int | None = None,
    seed: int = 0,
    timeout_s: float = 900.0,
    echo: bool = False,
    faces: int = 0,
    mount_error: np.ndarray | None = None,
    bundle: Path = DEFAULT_BUNDLE,
    technician: dict[str, Any] | None = None,
) -> tuple[int, Technician]:
    """The wizard in a pseudo-terminal against the bench robot; returns its exit code and the
    technician (with the transcript). ``layer_tolerance`` 0 (the default here, not the wizard's)
    measures exactly ``repeats`` rounds. ``faces`` > 0 runs step 6 too (``--faces``), retraining
    ``bundle``'s classifier into ``work/bundle``; ``technician`` sets ``Technician`` fields
    (``skip_faces``, ``wrong_faces``, ``disturb``)."""
    from onboard.bus.tcphub import Hub, TcpHubBus

    work.mkdir(parents=True, exist_ok=True)
    hub = Hub().start()
    config = work / "bus.toml"  # the wizard's bus: the hub, in lock-step with the bench robot
    config.write_text(
        to_toml(
            ServiceConfig(bus=BusConfig("tcp", str(hub.port)), control=ControlConfig(clock="bus"))
        )
    )
    bus = TcpHubBus(channel=hub.port)
    robot = robot_on_bench(spools, tau_s, silent, seed, mount_error)(bus)
    tech = Technician(
        robot,
        np.random.default_rng(seed + 1),
        mistakes=dict(mistakes or {}),
        stop_after=stop_after,
        **(technician or {}),
    )
    stop = threading.Event()
    sim = threading.Thread(
        target=robot.run, args=(1e6,), kwargs={"stop": stop}, name="bench-robot", daemon=True
    )
    sim.start()
    master, proc = _start_wizard(config, work, repeats, layer_tolerance, max_repeats, faces, bundle)
    try:
        _converse(proc, master, tech, timeout_s, echo)
        if proc.poll() is None:
            proc.kill()
        rc = proc.wait()
    finally:
        os.close(master)
        stop.set()
        sim.join(timeout=10)
        bus.shutdown()
        hub.close()
    return rc, tech


def _start_wizard(
    config: Path,
    work: Path,
    repeats: int,
    layer_tolerance: float,
    max_repeats: int,
    faces: int,
    bundle: Path,
) -> tuple[int, subprocess.Popen[bytes]]:
    """``python -m calibration`` on a new pseudo-terminal; its master end and the process."""
    master, slave = pty.openpty()
    cmd = [
        sys.executable, "-m", "calibration",
        "--config", str(config),
        "--out", str(work / "calibration.toml"),
        "--report", str(work / "report"),
        "--repeats", str(repeats),
        "--layer-tolerance", str(layer_tolerance),
        "--max-repeats", str(max_repeats),
        "--faces", str(faces),
        "--bundle", str(bundle),
        "--bundle-out", str(work / "bundle"),
    ]  # fmt: skip
    proc = subprocess.Popen(
        cmd,
        stdin=slave,
        stdout=slave,
        stderr=slave,
        close_fds=True,
        # the technician's Ctrl-C must reach the wizard even when these tests run from a shell
        # that started them with SIGINT ignored (a background job), which children inherit
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    os.close(slave)
    return master, proc


def _converse(
    proc: subprocess.Popen[bytes], master: int, tech: Technician, timeout_s: float, echo: bool
) -> None:
    """Read the wizard's terminal and answer its prompts as ``tech`` would, until it exits, the
    time is up, or it outlives a Ctrl-C by ``STOP_GRACE_S``; the transcript goes to ``tech``."""
    buf = ""
    deadline = time.monotonic() + timeout_s
    interrupted: float | None = None  # when Ctrl-C was sent
    while proc.poll() is None and time.monotonic() < deadline:
        if interrupted is not None and time.monotonic() - interrupted > STOP_GRACE_S:
            tech.transcript.append(
                f"technician: the wizard was still running {STOP_GRACE_S:.0f} s after Ctrl-C"
            )
            break  # killed by the caller
        r, _, _ = select.select([master], [], [], 0.5)
        if not r:
            continue
        try:
            chunk = os.read(master, 4096).decode(errors="replace")
        except OSError:
            break
        if echo:
            sys.stdout.write(chunk)
        buf += chunk
        *lines, buf = buf.split("\n")
        tech.transcript += lines
        # a prompt is normally the unfinished last line; another thread's log line written
        # right after it ends that line, so a finished line can hold an unanswered prompt too
        # (an answered prompt's line was consumed when it was answered)
        asked = [m.group(1) for line in lines if (m := PROMPT_IN_LINE.search(line))]
        m = PROMPT.search(buf)
        if m:
            tech.transcript.append(buf)
            asked.append(m.group(1))
            buf = ""
        for qid in asked:
            reply = tech.answer(qid)
            if reply is None:  # walk away: interrupt the wizard like Ctrl-C
                proc.send_signal(signal.SIGINT)
                interrupted = time.monotonic() if interrupted is None else interrupted
                break
            os.write(master, (reply + "\n").encode())
    try:
        rest = os.read(master, 65536).decode(errors="replace")
        tech.transcript += rest.split("\n")
    except OSError:
        pass


def perturbed_robot(seed: int = 7) -> tuple[SpoolParams, np.ndarray]:
    """Every spool +-10 % radius, +-10 % layering, +-20 mm offset; motor tau 30-80 ms."""
    rng = np.random.default_rng(seed)
    spools = SpoolParams.nominal().perturbed(rng, radius_frac=0.1, layer_frac=0.1, offset_m=0.02)
    return spools, rng.uniform(0.03, 0.08, 24)


def perturbed_imus(seed: int = 7, clocking_deg: float = 180.0, tilt_deg: float = 3.0) -> np.ndarray:
    """Every module's IMU as mounted: clocked about its bar by any angle (default), tilted up to
    3 degrees (``sim.physics.sensors.mount_errors``; ``sim.physics.worldspec.WorldSpec(imu_mount_seed=seed)``
    builds the same robot)."""
    from sim.physics.sensors import mount_errors

    return mount_errors(np.random.default_rng(seed), clocking_deg, tilt_deg)


def by_hand(work: Path, seed: int, lines: Any = None) -> int:
    """The perturbed bench robot on a TCP hub for a person at the wizard (``--by-hand``): prints
    the wizard's command, then reads ``lines`` (default stdin): a module number prints its true
    rest length (the rule, read to 0.1 mm), ``face N`` rolls the robot onto face N, ``q`` ends."""
    from onboard.bus.tcphub import Hub, TcpHubBus

    work.mkdir(parents=True, exist_ok=True)
    spools, tau = perturbed_robot(seed)
    hub = Hub().start()
    config = work / "bus.toml"
    config.write_text(
        to_toml(
            ServiceConfig(bus=BusConfig("tcp", str(hub.port)), control=ControlConfig(clock="bus"))
        )
    )
    bus = TcpHubBus(channel=hub.port)
    robot = robot_on_bench(spools, tau, seed=seed, mount_error=perturbed_imus(seed))(bus)
    stop = threading.Event()
    sim = threading.Thread(
        target=robot.run, args=(1e6,), kwargs={"stop": stop}, name="bench-robot", daemon=True
    )
    sim.start()
    print(
        f"The simulated bench robot (seed {seed}: every spool and IMU perturbed) is on the TCP hub "
        f"at port {hub.port}. Run the wizard in another terminal:\n\n"
        f"  {sys.executable} -m calibration --config {config} --out {work / 'calibration.toml'} "
        f"--report {work / 'report'} --bundle {DEFAULT_BUNDLE} --bundle-out {work / 'bundle'}\n\n"
        "and answer it from here: type a module number (0-23) to read its cable with the rule, "
        "'face N' when it asks you to roll the robot onto face N, 'q' to stop.",
        flush=True,
    )
    try:
        for line in lines if lines is not None else sys.stdin:
            words = line.split()
            if not words:
                continue
            if words[0] in ("q", "quit", "exit"):
                break
            if words[0] == "face" and len(words) == 2 and words[1].isdigit():
                face = int(words[1])
                if not 0 <= face < 20:
                    print("faces are 0..19", flush=True)
                    continue
                done = robot.call_soon(lambda r, f=face: r.place_on_face(f, 1000 + 10 * f + 1))
                # the robot moves on when the wizard commands it; placed within its next period
                print(f"robot rolled onto face {face}" if done.wait(30.0) else
                      "the robot has not taken it yet (is the wizard running?)", flush=True)  # fmt: skip
            elif words[0].isdigit() and 0 <= int(words[0]) < 24:
                k = int(words[0])
                true_m = float(robot.spools.rest_length(robot.theta)[k])
                print(f"m{k}: {1000 * true_m:.1f} mm", flush=True)
            else:
                print("a module number 0-23, 'face N' or 'q'", flush=True)
    finally:
        stop.set()
        sim.join(timeout=10)
        bus.shutdown()
        hub.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = cli.ArgumentParser(
        prog="python -m sim.technician",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", default="out/calibration-sim")
    p.add_argument("--repeats", type=cli.integer(1, 100), default=4)
    p.add_argument("--layer-tolerance", type=cli.number(0.0, 1.0), default=0.02)
    p.add_argument("--max-repeats", type=cli.integer(1, 1000), default=48)
    p.add_argument("--seed", type=cli.integer(0, 2**32 - 1), default=7)
    p.add_argument(
        "--faces", type=cli.integer(0, 20), default=20, help="faces for step 6 (0 skips it)"
    )
    p.add_argument(
        "--by-hand",
        action="store_true",
        help="no simulated technician: run the wizard yourself against the bench robot",
    )
    a = p.parse_args(argv)
    if a.faces and a.faces < 3:
        p.error("--faces must be 0 (skip) or 3..20")
    if a.by_hand:
        return by_hand(Path(a.out), a.seed)
    spools, tau = perturbed_robot(a.seed)
    print(
        f"sim.technician: the perturbed bench robot (seed {a.seed}) and the wizard start; the "
        "wizard's terminal follows, answered by the simulated technician",
        file=sys.stderr,
        flush=True,
    )
    rc, _ = run_wizard(
        Path(a.out),
        spools,
        tau,
        repeats=a.repeats,
        layer_tolerance=a.layer_tolerance,
        max_repeats=a.max_repeats,
        echo=True,
        faces=a.faces,
        mount_error=perturbed_imus(a.seed),
    )
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
