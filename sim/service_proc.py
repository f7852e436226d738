"""The unchanged onboard service as the thing under test: its configuration for a run against
the simulated robot (built with the config API, written with ``onboard.config.to_toml``), and the
service as its own process (``python -m onboard.daemon``), started and stopped with its summary.
Used by ``sim.hil``, ``sim.bench_onboard``, ``sim.bus_flood`` and ``sim.fuzz``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

from onboard.bus.transport import BusConfig
from onboard.config import (
    ControlConfig,
    FilesConfig,
    LimitsConfig,
    ServiceConfig,
    TelemetryConfig,
    to_toml,
)
from onboard.telemetry import latest_run


def service_config(
    *,
    interface: str,
    channel: str,
    bundle: str,
    telemetry_dir: str,
    rate_m_s: float,
    calibration: str = "",
    heading_deg: float = 0.0,
    retry_s: float = 5.0,
    clock: str = "bus",
    cpu_dma_latency_us: int = -1,
) -> ServiceConfig:
    """The service's configuration for a run against the simulated robot (validated by the
    config's own dataclasses; written for the service's process with ``onboard.config.to_toml``)."""
    return ServiceConfig(
        bus=BusConfig(interface=interface, channel=channel),
        control=ControlConfig(
            clock=clock, heading_deg=heading_deg, cpu_dma_latency_us=cpu_dma_latency_us
        ),
        limits=LimitsConfig(rate_m_s=rate_m_s),
        files=FilesConfig(bundle=bundle, calibration=calibration, retry_s=retry_s),
        telemetry=TelemetryConfig(dir=telemetry_dir),
    )


def write_service_toml(out: Path, cfg: ServiceConfig) -> Path:
    """``out/service.toml`` holding ``cfg`` (``onboard.config.to_toml``): the file the service's
    process is started with, and the record of what a run used."""
    path = out / "service.toml"
    path.write_text(to_toml(cfg))
    return path


def write_hub_service_toml(
    out: Path,
    port: int,
    bundle: str,
    rate_m_s: float,
    clock: str = "bus",
    cpu_dma_latency_us: int = -1,
) -> Path:
    """``out/service.toml`` for a service on the TCP hub at ``port``, its telemetry in
    ``out/telemetry`` (the benchmarks' and the fuzz run's service)."""
    cfg = service_config(
        interface="tcp",
        channel=str(port),
        bundle=bundle,
        telemetry_dir=str(out / "telemetry"),
        rate_m_s=rate_m_s,
        clock=clock,
        cpu_dma_latency_us=cpu_dma_latency_us,
    )
    return write_service_toml(out, cfg)


SERVICE_CMD = (sys.executable, "-m", "onboard.daemon")  # this interpreter's service


def start_service_process(
    config: Path,
    log_level: str = "WARNING",
    env: dict[str, str] | None = None,
    stderr: Any = None,
    cmd: tuple[str, ...] | list[str] = SERVICE_CMD,
) -> subprocess.Popen[str]:
    """The unchanged onboard service as its own process (``python -m onboard.daemon``, or
    ``cmd``: any installed ``superball-onboard``, e.g. a robot computer's from its own wheel);
    ``env``: variables to set for it (``NOTIFY_SOCKET``, ...); ``stderr``: a file for its
    stderr (default: ours)."""
    return subprocess.Popen(
        [*cmd, "--config", str(config), "--log-level", log_level],
        stdout=subprocess.PIPE,
        stderr=sys.stderr if stderr is None else stderr,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1", **(env or {})),
    )


def stop_service_process(proc: subprocess.Popen[str], telemetry_dir: Path) -> dict[str, float]:
    """SIGTERM, wait, and the service's summary (``summary.json`` of its newest telemetry run,
    ``onboard.telemetry.Telemetry.write_summary``)."""
    proc.terminate()
    try:
        proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"onboard service exited with {proc.returncode}")
    try:
        doc = json.loads((latest_run(telemetry_dir) / "summary.json").read_text())
    except (OSError, ValueError) as err:
        raise RuntimeError(
            f"the onboard service wrote no summary in {telemetry_dir}: {err}"
        ) from err
    return {k: float(v) for k, v in doc.items() if isinstance(v, int | float)}
