"""A loopback CAN hub over TCP on 127.0.0.1, for tests and demos across processes.

There is no vcan on these machines (REFERENCE.md section 4). The hub relays every frame a client
sends to every other client, in order, like a bus without arbitration. Clients are python-can
buses (``TcpHubBus``), so the service and the simulated robot use them exactly like SocketCAN.

Wire format per frame: ``<IBd8s`` = arbitration id (bit 31: extended, bit 30: remote,
bit 29: error), dlc, timestamp, 8 data bytes (25 bytes).

Run a hub on its own: ``python -m onboard.bus.tcphub --port 29536``.
"""

from __future__ import annotations

import argparse
import logging
import select
import socket
import struct
import threading
import time
from typing import Any

import can

log = logging.getLogger(__name__)

FRAME = struct.Struct("<IBd8s")
EXT, RTR, ERR = 1 << 31, 1 << 30, 1 << 29
DEFAULT_PORT = 29536


def pack(msg: can.Message) -> bytes:
    fid = (
        msg.arbitration_id
        | (EXT if msg.is_extended_id else 0)
        | (RTR if msg.is_remote_frame else 0)
    )
    fid |= ERR if msg.is_error_frame else 0
    data = bytes(msg.data)[:8]
    return FRAME.pack(fid, len(data), msg.timestamp or time.time(), data.ljust(8, b"\0"))


def unpack(raw: bytes) -> can.Message:
    fid, dlc, ts, data = FRAME.unpack(raw)
    return can.Message(
        arbitration_id=fid & 0x1FFFFFFF,
        is_extended_id=bool(fid & EXT),
        is_remote_frame=bool(fid & RTR),
        is_error_frame=bool(fid & ERR),
        dlc=min(dlc, 8),
        data=data[: min(dlc, 8)],
        timestamp=ts,
    )


class Hub:
    """The relay. ``start()`` runs it in a daemon thread; ``close()`` stops it."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0) -> None:
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise ValueError("the hub only listens on the loopback interface")
        self._server = socket.create_server((host, port))
        self._server.setblocking(False)
        self.port = self._server.getsockname()[1]
        self._clients: list[socket.socket] = []
        self._buffers: dict[socket.socket, bytes] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames_relayed = 0

    def start(self) -> Hub:
        self._thread = threading.Thread(target=self.serve, name="can-tcp-hub", daemon=True)
        self._thread.start()
        return self

    def serve(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self._server, *self._clients], [], [], 0.05)
            for s in ready:
                if s is self._server:
                    try:
                        conn, _ = self._server.accept()
                    except BlockingIOError:
                        continue
                    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    self._clients.append(conn)
                    self._buffers[conn] = b""
                    continue
                try:
                    chunk = s.recv(65536)
                except OSError:
                    chunk = b""
                if not chunk:
                    self._drop(s)
                    continue
                buf = self._buffers[s] + chunk
                n = len(buf) // FRAME.size * FRAME.size
                self._buffers[s] = buf[n:]
                if n:
                    for other in list(self._clients):
                        if other is not s:
                            try:
                                other.sendall(buf[:n])
                            except OSError:
                                self._drop(other)
                    self.frames_relayed += n // FRAME.size

    def _drop(self, s: socket.socket) -> None:
        if s in self._clients:
            self._clients.remove(s)
            self._buffers.pop(s, None)
            s.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        for c in list(self._clients):
            self._drop(c)
        self._server.close()


class TcpHubBus(can.BusABC):
    """A python-can bus attached to a ``Hub``: ``channel`` is "host:port" or a port number."""

    def __init__(
        self, channel: Any = DEFAULT_PORT, connect_timeout_s: float = 5.0, **kwargs: Any
    ) -> None:
        host, port = "127.0.0.1", DEFAULT_PORT
        if isinstance(channel, int):
            port = channel
        elif isinstance(channel, str) and channel:
            host, _, p = channel.rpartition(":") if ":" in channel else ("127.0.0.1", "", channel)
            port = int(p)
        deadline = time.monotonic() + connect_timeout_s
        while True:
            try:
                self._sock = socket.create_connection((host or "127.0.0.1", port), timeout=1.0)
                break
            except OSError as err:
                if time.monotonic() > deadline:
                    raise can.CanInitializationError(f"no CAN hub at {host}:{port}: {err}") from err
                time.sleep(0.05)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock.settimeout(
            None
        )  # blocking; receives only read after select() says data is there
        self._buf = b""
        self.channel_info = f"tcp-hub {host}:{port}"
        super().__init__(channel=channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            self._sock.sendall(pack(msg))
        except OSError as err:
            raise can.CanOperationError(f"CAN hub connection lost: {err}") from err

    def send_many(self, msgs: list[can.Message]) -> None:
        """Several frames in one write (one wake-up of the hub instead of one per frame); all
        or, when the connection is lost, an error (the frames already written stay sent)."""
        try:
            self._sock.sendall(b"".join(pack(m) for m in msgs))
        except OSError as err:
            raise can.CanOperationError(f"CAN hub connection lost: {err}") from err

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if len(self._buf) >= FRAME.size:
            raw, self._buf = self._buf[: FRAME.size], self._buf[FRAME.size :]
            return unpack(raw), False
        ready, _, _ = select.select([self._sock], [], [], timeout)
        if not ready:
            return None, False
        try:
            chunk = self._sock.recv(65536)
        except BlockingIOError:
            return None, False
        except OSError as err:
            raise can.CanOperationError(f"CAN hub connection lost: {err}") from err
        if not chunk:
            raise can.CanOperationError("CAN hub closed the connection")
        self._buf += chunk
        if len(self._buf) >= FRAME.size:
            raw, self._buf = self._buf[: FRAME.size], self._buf[FRAME.size :]
            return unpack(raw), False
        return None, False

    def shutdown(self) -> None:
        super().shutdown()
        self._sock.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m onboard.bus.tcphub",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--port", type=int, default=DEFAULT_PORT)
    a = p.parse_args(argv)
    hub = Hub(port=a.port)
    print(f"CAN hub on 127.0.0.1:{hub.port}", flush=True)
    try:
        hub.serve()
    except KeyboardInterrupt:
        pass
    finally:
        hub.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
