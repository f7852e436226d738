"""The service's CPU wake-up latency request (onboard.latency, [control] cpu_dma_latency_us)."""

import logging
import struct

import pytest

from onboard.config import parse_config
from onboard.latency import LatencyRequest


def test_the_request_is_written_held_and_released(tmp_path):
    dev = tmp_path / "cpu_dma_latency"  # stands in for the character device
    dev.write_bytes(b"")
    req = LatencyRequest(0, str(dev))
    assert req.held
    assert struct.unpack("=i", dev.read_bytes()) == (0,)
    req.release()
    assert not req.held
    req.release()  # twice is harmless


def test_off_by_default_and_a_missing_device_is_a_warning_not_a_crash(tmp_path, caplog):
    assert parse_config("").control.cpu_dma_latency_us == -1
    assert not LatencyRequest(-1, str(tmp_path / "never-opened")).held
    with caplog.at_level(logging.WARNING, logger="onboard.latency"):
        req = LatencyRequest(0, str(tmp_path / "missing"))
    assert not req.held
    assert "cpu_dma_latency_us=0 not applied: cannot open" in caplog.text


def test_out_of_range_values_are_refused_by_the_config():
    assert parse_config("[control]\ncpu_dma_latency_us = 0\n").control.cpu_dma_latency_us == 0
    for bad in ("-2", "2000000"):
        with pytest.raises(ValueError, match="cpu_dma_latency_us"):
            parse_config(f"[control]\ncpu_dma_latency_us = {bad}\n")
    with pytest.raises(ValueError, match="cpu_dma_latency_us: expected `int`"):
        parse_config('[control]\ncpu_dma_latency_us = "0"\n')


def test_the_robot_config_asks_for_polling_idle():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "deploy" / "service.toml").read_text()
    assert parse_config(text).control.cpu_dma_latency_us == 0
