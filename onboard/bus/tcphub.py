"""A loopback CAN hub over TCP on 127.0.0.1, for tests and demos across processes.

There is no vcan on these machines (docs/platform-facts.md section 3). The hub relays every frame a client
sends to every other client, in order, like a bus without arbitration. Clients are python-can
buses (``TcpHubBus``), so the service and the simulated robot use them exactly like SocketCAN.

Wire format per frame: ``<IBd8s`` = arbitration id (bit 31: extended, bit 30: remote,
bit 29: error), dlc, timestamp, 8 data bytes (25 bytes).

Run a hub on its own: ``python -m onboard.bus.tcphub --port 29536``.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import resource
import select
import selectors
import socket
import struct
import sys
import threading
import time
from typing import Any

import can

from onboard import cli

log = logging.getLogger(__name__)

FRAME = struct.Struct("<IBd8s")
EXT, RTR, ERR = 1 << 31, 1 << 30, 1 << 29
DEFAULT_PORT = 29536
SEND_TIMEOUT_S = 0.5  # a hub that takes nothing for this long: the send fails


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


MAX_QUEUE_BYTES = 4 << 20  # per client: 170,000 frames, about a minute of the bus's traffic
STALL_S = 2.0  # a client with frames waiting that took none for this long has stopped reading
SEND_BUFFER_BYTES = 256 << 10  # the kernel's share of a client's queue, kept small
MAX_CLIENTS = 4096


class _Client:
    __slots__ = ("sock", "inbuf", "out", "events", "stalled_since")

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.inbuf = b""
        self.out = bytearray()  # frames waiting to be written to this client
        self.events = selectors.EVENT_READ
        self.stalled_since = 0.0  # when its queue last stopped draining (0: it is draining)


class Hub:
    """The relay. ``start()`` runs it in a daemon thread; ``close()`` stops it.

    One thread, non-blocking sockets on a ``selectors`` selector (epoll: no limit on the number
    of descriptors, unlike ``select()``). Every client has its own bounded send queue
    (``max_queue_bytes``): a client that stops reading is dropped when its queue is full, and
    nobody else waits for it. Above ``max_clients`` a new connection is closed at once; when the
    process runs out of descriptors, accepting pauses for a moment instead of failing.
    A client whose queue made no progress for ``stall_s`` is dropped too.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        max_queue_bytes: int = MAX_QUEUE_BYTES,
        max_clients: int = MAX_CLIENTS,
        stall_s: float = STALL_S,
    ) -> None:
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise ValueError("the hub only listens on the loopback interface")
        self._server = socket.create_server((host, port), backlog=128)
        self._server.setblocking(False)
        self.port = self._server.getsockname()[1]
        self.max_queue_bytes = max_queue_bytes
        self.max_clients = max_clients
        self.stall_s = stall_s
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._server, selectors.EVENT_READ, None)
        self._clients: dict[socket.socket, _Client] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._accept_paused_until = 0.0
        self.frames_relayed = 0
        self.dropped_slow = 0  # clients dropped because their queue was full
        self.refused = 0  # connections closed at once (too many clients, no descriptors)

    @property
    def clients(self) -> int:
        return len(self._clients)

    def start(self) -> Hub:
        self._thread = threading.Thread(target=self.serve, name="can-tcp-hub", daemon=True)
        self._thread.start()
        return self

    def serve(self) -> None:
        while not self._stop.is_set():
            if self._accept_paused_until and time.monotonic() >= self._accept_paused_until:
                self._accept_paused_until = 0.0
                self._sel.register(self._server, selectors.EVENT_READ, None)
            for key, events in self._sel.select(0.05):
                if key.data is None:
                    self._accept()
                    continue
                c: _Client = key.data
                if events & selectors.EVENT_READ:
                    self._read(c)
                if events & selectors.EVENT_WRITE and c.sock in self._clients:
                    self._flush(c)
            now = time.monotonic()
            for c in [c for c in self._clients.values() if c.stalled_since]:
                if now - c.stalled_since > self.stall_s:
                    self._drop_slow(c, f"took no frames for {now - c.stalled_since:.1f} s")

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self._server.accept()
            except BlockingIOError:
                return
            except OSError as err:  # EMFILE / ENFILE: out of descriptors; pause accepting
                log.warning("hub: cannot accept a connection: %s; pausing 0.1 s", err)
                self.refused += 1
                self._sel.unregister(self._server)
                self._accept_paused_until = time.monotonic() + 0.1
                return
            if len(self._clients) >= self.max_clients:
                self.refused += 1
                conn.close()
                continue
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
            c = _Client(conn)
            self._clients[conn] = c
            self._sel.register(conn, c.events, c)

    def _read(self, c: _Client) -> None:
        try:
            chunk = c.sock.recv(65536)
        except BlockingIOError:
            return
        except OSError:
            chunk = b""
        if not chunk:
            self._drop(c)
            return
        buf = c.inbuf + chunk
        n = len(buf) // FRAME.size * FRAME.size
        c.inbuf = buf[n:]
        if not n:
            return
        frames = buf[:n]
        for other in list(self._clients.values()):
            if other is c:
                continue
            if len(other.out) + n > self.max_queue_bytes:
                self.dropped_slow += 1
                log.warning(
                    "hub: dropped a client that stopped reading (%d bytes queued)", len(other.out)
                )
                self._drop(other)
                continue
            other.out += frames
            self._flush(other)
        self.frames_relayed += n // FRAME.size

    def _flush(self, c: _Client) -> None:
        if c.out:
            try:
                sent = c.sock.send(c.out)
            except BlockingIOError:
                sent = 0
            except OSError:
                self._drop(c)
                return
            del c.out[:sent]
            if sent:
                c.stalled_since = 0.0
            elif not c.stalled_since:
                c.stalled_since = time.monotonic()
        want = selectors.EVENT_READ | (selectors.EVENT_WRITE if c.out else 0)
        if want != c.events:
            c.events = want
            self._sel.modify(c.sock, want, c)

    def _drop_slow(self, c: _Client, why: str) -> None:
        self.dropped_slow += 1
        log.warning("hub: dropped a client that stopped reading (%s)", why)
        self._drop(c)

    def _drop(self, c: _Client) -> None:
        if self._clients.pop(c.sock, None) is not None:
            try:
                self._sel.unregister(c.sock)
            except (KeyError, ValueError):
                pass
            c.sock.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        for c in list(self._clients.values()):
            self._drop(c)
        self._sel.close()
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
        # receives only read after select() says data is there; a send the hub does not take
        # within the timeout is an error, not a stall
        self._sock.settimeout(SEND_TIMEOUT_S)
        self._buf = bytearray()
        self._pos = 0
        self._poll = select.poll()  # not select(): it fails on descriptors above 1023
        self._poll.register(self._sock, select.POLLIN)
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

    def discard(self) -> int:
        """Throw away every byte waiting (a client that only sends must still take what the
        hub relays to it, or be dropped as one that stopped reading); returns the bytes."""
        n = len(self._buf) - self._pos
        self._buf, self._pos = bytearray(), 0
        while self._poll.poll(0):
            try:
                chunk = self._sock.recv(1 << 20)
            except (BlockingIOError, TimeoutError):
                break
            except OSError as err:
                raise can.CanOperationError(f"CAN hub connection lost: {err}") from err
            if not chunk:
                raise can.CanOperationError("CAN hub closed the connection")
            n += len(chunk)
        return n

    def _next(self) -> can.Message | None:
        if len(self._buf) - self._pos < FRAME.size:
            return None
        raw = bytes(self._buf[self._pos : self._pos + FRAME.size])
        self._pos += FRAME.size
        if self._pos > 1 << 16:  # compact now and then (not per frame: O(n) each time)
            del self._buf[: self._pos]
            self._pos = 0
        return unpack(raw)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self._next()
        if msg is not None:
            return msg, False
        wait_ms = -1 if timeout is None else max(0, math.ceil(1000 * timeout))
        if not self._poll.poll(wait_ms):
            return None, False
        try:
            chunk = self._sock.recv(65536)
        except (BlockingIOError, TimeoutError):
            return None, False
        except OSError as err:
            raise can.CanOperationError(f"CAN hub connection lost: {err}") from err
        if not chunk:
            raise can.CanOperationError("CAN hub closed the connection")
        self._buf += chunk
        return self._next(), False

    def shutdown(self) -> None:
        super().shutdown()
        self._sock.close()


def main(argv: list[str] | None = None) -> int:
    p = cli.ArgumentParser(
        prog="python -m onboard.bus.tcphub",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--port", type=cli.integer(0, 65535), default=DEFAULT_PORT, help="0: any free")
    a = p.parse_args(argv)
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard == resource.RLIM_INFINITY or soft < hard:  # one descriptor per client
        with contextlib.suppress(ValueError, OSError):
            resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, 65536), hard))
    try:
        hub = Hub(port=a.port)
    except OSError as err:
        print(f"{p.prog}: error: cannot listen on 127.0.0.1:{a.port}: {err}", file=sys.stderr)
        return cli.EXIT_ERROR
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
