"""Open the bus named by configuration: SocketCAN (robot), slcan over a serial port (bench USB
adapters, pyserial), python-can ``virtual`` (tests in one process), or ``tcp`` (the loopback hub
of ``onboard.bus.tcphub``, for two processes)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

INTERFACES = ("socketcan", "slcan", "virtual", "tcp")
# the classic CAN bit rates (CiA 301); the bus load budget in docs/bus.md assumes 1 Mbit/s
BITRATES = (10_000, 20_000, 50_000, 125_000, 250_000, 500_000, 800_000, 1_000_000)


@dataclass(frozen=True)
class BusConfig:
    # socketcan (the robot), slcan (a USB adapter), virtual (one process), tcp (the hub)
    interface: str = "virtual"
    channel: str = "superball"  # socketcan: the interface (can0); slcan: the serial device
    bitrate: int = 1_000_000  # bits/s (the robot's bus: 1 Mbit/s)

    def __post_init__(self) -> None:
        if self.interface not in INTERFACES:
            raise ValueError(f"interface must be one of {INTERFACES}, got {self.interface!r}")
        if self.bitrate not in BITRATES:
            raise ValueError(f"bitrate must be one of {BITRATES}, got {self.bitrate!r}")
        if not isinstance(self.channel, str) or len(self.channel) > 200:
            raise ValueError(
                f"channel must be a string of at most 200 characters, got {self.channel!r}"
            )


def open_bus(cfg: BusConfig) -> Any:
    """A python-can bus for ``cfg``; raises ``can.CanInitializationError`` when it cannot open."""
    import can

    if cfg.interface == "tcp":
        from onboard.bus.tcphub import TcpHubBus

        return TcpHubBus(channel=cfg.channel)
    if cfg.interface == "virtual":
        return can.Bus(interface="virtual", channel=cfg.channel, receive_own_messages=False)
    if cfg.interface == "slcan":
        # channel: serial device, e.g. /dev/ttyACM0; sleep_after_open=0 (docs/platform-facts.md section 3)
        return can.Bus(
            interface="slcan", channel=cfg.channel, bitrate=cfg.bitrate, sleep_after_open=0
        )
    return can.Bus(interface="socketcan", channel=cfg.channel)
