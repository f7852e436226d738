"""The onboard service's configuration: frozen dataclasses loaded from TOML and validated.

Every key is checked for type, finiteness and range on construction; the ``ValueError`` names the
key (``[section] key``). ``deploy/service.toml`` lists every key with its meaning; the ranges are
below, each with why. The rest-length bounds may narrow, never widen, the robot's physical range
(paper Table 1: 0.25..0.75 b); ``[robot] bar_length_m`` is b, the one the bounds scale with and
the one a bundle must have been made for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from onboard.bus.transport import BusConfig
from onboard.constants import BAR_LENGTH_M, REST_MAX_B, REST_MIN_B
from onboard.schema import from_toml


def check_range(
    where: str, value: float, lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False
) -> None:
    """``ValueError`` naming ``where`` unless ``value`` is a finite number in the range."""
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = (value > lo if lo_open else value >= lo) and (value < hi if hi_open else value <= hi)
    if not ok:
        left, right = "(" if lo_open else "[", ")" if hi_open else "]"
        raise ValueError(
            f"{where} must be a finite number in {left}{lo:g}, {hi:g}{right}, got {value!r}"
        )


@dataclass(frozen=True)
class RobotConfig:
    bar_length_m: float = BAR_LENGTH_M  # b

    def __post_init__(self) -> None:
        check_range("[robot] bar_length_m", self.bar_length_m, 0.3, 5.0)


@dataclass(frozen=True)
class ControlConfig:
    rate_hz: float = 10.0  # the policy's rate (paper: 10 Hz)
    pid_rate_hz: float = 50.0  # the spool PID and motor command rate
    clock: str = "monotonic"  # "monotonic" (robot) or "bus" (lock-step with a simulated robot)
    heading_deg: float = 0.0  # commanded direction in the first bottom triangle's frame
    debounce: int = 3  # identical classifier answers before a new bottom triangle is accepted
    # PM QoS wake-up latency held while running (onboard.latency): -1 off, 0 keeps CPUs polling
    cpu_dma_latency_us: int = -1

    def __post_init__(self) -> None:
        check_range("[control] cpu_dma_latency_us", self.cpu_dma_latency_us, -1, 1_000_000)
        if self.clock not in ("monotonic", "bus"):
            raise ValueError("[control] clock must be 'monotonic' or 'bus'")
        check_range("[control] rate_hz", self.rate_hz, 0.0, 100.0, lo_open=True)
        check_range("[control] pid_rate_hz", self.pid_rate_hz, 1.0, 1000.0)
        if self.rate_hz > self.pid_rate_hz:
            raise ValueError("[control] rate_hz must be <= pid_rate_hz")
        ratio = self.pid_rate_hz / self.rate_hz
        if abs(ratio - round(ratio)) > 1e-9:
            raise ValueError("[control] pid_rate_hz must be a whole multiple of rate_hz")
        check_range("[control] heading_deg", self.heading_deg, -360.0, 360.0)
        check_range("[control] debounce", self.debounce, 1, 50)


@dataclass(frozen=True)
class LimitsConfig:
    rest_min_b: float = REST_MIN_B  # the shortest commanded rest length, in bar lengths b
    rest_max_b: float = REST_MAX_B  # the longest (paper Table 1: 0.25..0.75 b)
    rate_m_s: float = 0.08  # commanded rest lengths move at most this fast
    stale_s: float = 0.1  # a module silent for longer puts the robot in safe hold
    resume_ticks: int = 5  # healthy PID ticks before leaving safe hold
    deadline_miss_periods: float = 2.0  # a tick later than this many periods is a fault
    # a measured rest length further than this outside the bounds is an invalid reading
    reading_margin_b: float = 0.05

    def __post_init__(self) -> None:
        # the bounds may narrow the robot's physical range, never widen it
        check_range("[limits] rest_min_b", self.rest_min_b, REST_MIN_B, REST_MAX_B)
        check_range("[limits] rest_max_b", self.rest_max_b, REST_MIN_B, REST_MAX_B)
        if not self.rest_min_b < self.rest_max_b:
            raise ValueError("[limits] rest_min_b must be < rest_max_b")
        # Fast's actuators move 0.30 m/s (paper Sec. 6); nothing on SBv2 moves faster
        check_range("[limits] rate_m_s", self.rate_m_s, 0.0, 0.5, lo_open=True)
        # the modules send STATE at 50 Hz: less than one period is always stale
        check_range("[limits] stale_s", self.stale_s, 0.02, 1.0)
        check_range("[limits] resume_ticks", self.resume_ticks, 1, 500)
        check_range("[limits] deadline_miss_periods", self.deadline_miss_periods, 1.0, 50.0)
        check_range("[limits] reading_margin_b", self.reading_margin_b, 0.0, 0.25)


@dataclass(frozen=True)
class FilesConfig:
    bundle: str = "models/quickstep-flat-normal"  # a registry name or a bundle folder
    calibration: str = ""  # empty: the shipped nominal calibration
    retry_s: float = 5.0  # how often a missing/corrupt bundle or calibration is retried

    def __post_init__(self) -> None:
        if not self.bundle:
            raise ValueError("[files] bundle must name a bundle directory")
        check_range("[files] retry_s", self.retry_s, 0.01, 3600.0)


@dataclass(frozen=True)
class TelemetryConfig:
    dir: str = "out/telemetry"  # one run-NNNN directory per run under it
    bus_log: bool = True  # raw bus log (candump .log, replayable with python-can)
    # a live Foxglove WebSocket server on 127.0.0.1 at this port (0: off; the telemetry extra)
    foxglove_port: int = 0

    def __post_init__(self) -> None:
        if not self.dir:
            raise ValueError("[telemetry] dir must name a directory")
        check_range("[telemetry] foxglove_port", self.foxglove_port, 0, 65535)


@dataclass(frozen=True)
class ServiceConfig:
    bus: BusConfig = field(default_factory=BusConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    files: FilesConfig = field(default_factory=FilesConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    duration_s: float = 0.0  # 0: run until SIGTERM

    def __post_init__(self) -> None:
        check_range("duration_s", self.duration_s, 0.0, 1e7)  # 0: forever; else < 4 months


def parse_config(text: str) -> ServiceConfig:
    """Parse service TOML (``onboard.schema``: types, unknown keys, then the ranges above);
    ``ConfigError`` (a ``ValueError``) names the bad key."""
    return from_toml(text, ServiceConfig)


def to_toml(cfg: ServiceConfig) -> str:
    """The TOML text of ``cfg``: ``parse_config(to_toml(cfg)) == cfg`` (programs that start the
    service, such as ``sim.hil``, build a ``ServiceConfig`` and write it with this)."""
    import json
    from dataclasses import asdict

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)  # a TOML basic string
        return repr(v)

    doc = asdict(cfg)
    lines = [f"{k} = {value(v)}" for k, v in doc.items() if not isinstance(v, dict)]
    for name, table in doc.items():
        if isinstance(table, dict):
            lines += ["", f"[{name}]", *(f"{k} = {value(v)}" for k, v in table.items())]
    return "\n".join(lines) + "\n"


def load_config(path: str | Path | None) -> ServiceConfig:
    """``ValueError`` (naming the file and the key) or ``OSError`` when it cannot be read."""
    if path is None:
        return ServiceConfig()
    text = Path(path).read_text()
    try:
        return parse_config(text)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
