"""The onboard service's configuration: frozen dataclasses loaded from TOML and validated.

See ``onboard/data/service-default.toml`` for every key with its default and meaning.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from onboard.bus.transport import BusConfig


@dataclass(frozen=True)
class ControlConfig:
    rate_hz: float = 10.0
    pid_rate_hz: float = 50.0
    clock: str = "monotonic"  # "monotonic" (robot) or "bus" (lock-step with a simulated robot)
    heading_deg: float = 0.0  # commanded direction in the first bottom triangle's frame
    debounce: int = 3
    # PM QoS wake-up latency held while running (onboard.latency): -1 off, 0 keeps CPUs polling
    cpu_dma_latency_us: int = -1

    def __post_init__(self) -> None:
        if not -1 <= self.cpu_dma_latency_us <= 1_000_000:
            raise ValueError("control.cpu_dma_latency_us must be -1 (off) or 0..1000000")
        if self.clock not in ("monotonic", "bus"):
            raise ValueError("control.clock must be 'monotonic' or 'bus'")
        if not (0 < self.rate_hz <= self.pid_rate_hz <= 1000):
            raise ValueError("need 0 < control.rate_hz <= control.pid_rate_hz <= 1000")
        ratio = self.pid_rate_hz / self.rate_hz
        if abs(ratio - round(ratio)) > 1e-9:
            raise ValueError("control.pid_rate_hz must be a whole multiple of control.rate_hz")
        if self.debounce < 1 or not math.isfinite(self.heading_deg):
            raise ValueError("control.debounce must be >= 1 and heading_deg finite")


@dataclass(frozen=True)
class LimitsConfig:
    rest_min_b: float = 0.25
    rest_max_b: float = 0.75
    rate_m_s: float = 0.08  # commanded rest lengths move at most this fast
    stale_s: float = 0.1  # a module silent for longer puts the robot in safe hold
    resume_ticks: int = 5  # healthy PID ticks before leaving safe hold
    deadline_miss_periods: float = 2.0  # a tick later than this many periods is a fault

    def __post_init__(self) -> None:
        if not 0 < self.rest_min_b < self.rest_max_b < 1.5:
            raise ValueError("need 0 < limits.rest_min_b < limits.rest_max_b")
        if self.rate_m_s <= 0 or self.stale_s <= 0 or self.resume_ticks < 1:
            raise ValueError("limits.rate_m_s, stale_s and resume_ticks must be positive")


@dataclass(frozen=True)
class FilesConfig:
    bundle: str = "models/quickstep-flat-normal"
    calibration: str = ""  # empty: the shipped nominal calibration
    retry_s: float = 5.0  # how often a missing/corrupt bundle or calibration is retried


@dataclass(frozen=True)
class TelemetryConfig:
    dir: str = "out/telemetry"
    bus_log: bool = True  # raw bus log (candump .log, replayable with python-can)


@dataclass(frozen=True)
class ServiceConfig:
    bus: BusConfig = field(default_factory=BusConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    files: FilesConfig = field(default_factory=FilesConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    duration_s: float = 0.0  # 0: run until SIGTERM


_SECTIONS = {
    "bus": BusConfig,
    "control": ControlConfig,
    "limits": LimitsConfig,
    "files": FilesConfig,
    "telemetry": TelemetryConfig,
}


def _section(cls: Any, data: Any, name: str) -> Any:
    if not isinstance(data, dict):
        raise ValueError(f"[{name}] must be a table")
    known = {f.name: f for f in fields(cls)}
    unknown = set(data) - set(known)
    if unknown:
        raise ValueError(f"[{name}] has unknown keys {sorted(unknown)}")
    kwargs = {}
    for k, v in data.items():
        default = getattr(cls(), k)
        if isinstance(default, float) and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if type(v) is not type(default):
            raise ValueError(f"[{name}] {k} must be {type(default).__name__}, got {v!r}")
        kwargs[k] = v
    return cls(**kwargs)


def parse_config(text: str) -> ServiceConfig:
    """Parse service TOML; ``ValueError`` names the bad key."""
    doc = tomllib.loads(text)
    unknown = set(doc) - set(_SECTIONS) - {"duration_s"}
    if unknown:
        raise ValueError(f"unknown configuration sections {sorted(unknown)}")
    parts = {name: _section(cls, doc.get(name, {}), name) for name, cls in _SECTIONS.items()}
    duration = float(doc.get("duration_s", 0.0))
    if duration < 0:
        raise ValueError("duration_s must be >= 0")
    return ServiceConfig(duration_s=duration, **parts)


def load_config(path: str | Path | None) -> ServiceConfig:
    if path is None:
        return ServiceConfig()
    return parse_config(Path(path).read_text())
