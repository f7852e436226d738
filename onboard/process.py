"""What the service asks of the operating system: systemd notifications and its own peak
memory."""

from __future__ import annotations

import os
import socket
from pathlib import Path


def sd_notify(message: str) -> None:
    """systemd notification (Type=notify, WatchdogSec): a datagram to $NOTIFY_SOCKET."""
    addr = os.environ.get("NOTIFY_SOCKET")
    if not addr:
        return
    if addr.startswith("@"):
        addr = "\0" + addr[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.connect(addr)
            s.sendall(message.encode())
    except OSError:
        pass


def peak_rss_mib() -> float:
    """Peak resident memory of this process (VmHWM), MiB; NaN where /proc is unavailable."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")
