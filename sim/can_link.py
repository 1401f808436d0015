"""CAN frames between two processes over 127.0.0.1 TCP: ``adaptor sim``'s bus where no Linux
``vcan`` exists.

The virtual PIPERs of ``adaptor sim`` serve their CAN bus on ``127.0.0.1:<port>`` with a
:class:`CanLinkHub`; a driver in another process opens it as the python-can interface
``canlink`` (:class:`CanLinkBus`, registered under python-can's ``can.interface`` entry
points, so a bus config ``{interface: canlink, channel: "127.0.0.1:47100"}`` is all a driver
needs). Every frame travels as SocketCAN's ``struct can_frame``: 16 bytes, the id with its
extended/remote/error flags, the DLC, three pad bytes, eight data bytes.

Why not python-can-remote (the WebSocket bridge this replaces): its client masks every frame
it sends byte by byte in Python, and the bridge stacked a virtual channel and two threads per
client on the device's side. Measured in ``adaptor demo``'s service process, the control loop
spent ~39 % of a core mostly on writing ~2,000 frames/s through it. Here a frame is one
``struct.pack`` and one ``send`` on each side, what a socketcan bus costs a driver.

Like a CAN bus, the hub is shared: a frame a client sends reaches the device and every other
client (a listener, a vendor SDK next to the driver). Unlike one, a client that stops reading
for a second is dropped rather than let stall the device's threads.
"""

from __future__ import annotations

import logging
import queue
import select
import socket
import struct
import threading
import time

import can

__all__ = ["CanLinkBus", "CanLinkHub", "FRAME_BYTES", "pack_frame", "unpack_frame"]

_log = logging.getLogger(__name__)

_FRAME = struct.Struct("=IB3x8s")  # linux/can.h struct can_frame
FRAME_BYTES = _FRAME.size
_EFF_FLAG, _RTR_FLAG, _ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
_EFF_MASK, _SFF_MASK = 0x1FFFFFFF, 0x7FF
_CLIENT_SEND_TIMEOUT_S = 1.0


def pack_frame(msg: can.Message) -> bytes:
    """``msg`` as a 16-byte ``can_frame`` (classic CAN: at most 8 data bytes)."""
    if msg.is_fd or len(msg.data) > 8:
        raise ValueError(f"canlink carries classic CAN frames (<= 8 data bytes), got {len(msg.data)} bytes")
    can_id = msg.arbitration_id & (_EFF_MASK if msg.is_extended_id else _SFF_MASK)
    if msg.is_extended_id:
        can_id |= _EFF_FLAG
    if msg.is_remote_frame:
        can_id |= _RTR_FLAG
    if msg.is_error_frame:
        can_id |= _ERR_FLAG
    return _FRAME.pack(can_id, msg.dlc if msg.is_remote_frame else len(msg.data), bytes(msg.data))


def unpack_frame(buf: bytes | bytearray | memoryview, offset: int = 0, channel: str | None = None) -> can.Message:
    """The message in the 16 bytes of ``buf`` at ``offset``, stamped now (``time.time()``)."""
    can_id, dlc, data = _FRAME.unpack_from(buf, offset)
    extended, remote = bool(can_id & _EFF_FLAG), bool(can_id & _RTR_FLAG)
    dlc = min(dlc, 8)
    return can.Message(
        timestamp=time.time(), arbitration_id=can_id & (_EFF_MASK if extended else _SFF_MASK),
        is_extended_id=extended, is_remote_frame=remote, is_error_frame=bool(can_id & _ERR_FLAG),
        dlc=dlc, data=b"" if remote else data[:dlc], channel=channel, is_rx=True, check=False,
    )  # fmt: skip


def _parse_channel(channel: object) -> tuple[str, int]:
    host, sep, port = str(channel).rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"canlink channel must be 'host:port' (e.g. '127.0.0.1:47100'), got {channel!r}")
    return host, int(port)


class CanLinkBus(can.BusABC):
    """python-can interface ``canlink``: one connection to a :class:`CanLinkHub`.

    Args:
        channel: ``"host:port"`` of the hub (``adaptor sim`` serves ``127.0.0.1:<port>``).
        connect_timeout_s: how long to wait for the hub to accept.
        **kwargs: python-can's bus options (``can_filters``, ...); ``bitrate`` and other
            physical-layer settings mean nothing here and are ignored.

    Raises:
        can.CanInitializationError: nobody accepts on ``channel``.
    """

    def __init__(self, channel: object, connect_timeout_s: float = 2.0, **kwargs: object) -> None:
        host, port = _parse_channel(channel)
        try:
            sock = socket.create_connection((host, port), timeout=connect_timeout_s)
        except OSError as err:
            raise can.CanInitializationError(f"canlink: no hub accepts on {host}:{port}: {err}") from err
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(None)
        self._sock = sock
        self._buf = bytearray()
        self._send_lock = threading.Lock()
        self.channel_info = f"canlink {host}:{port}"
        self._channel = f"{host}:{port}"
        kwargs = {k: v for k, v in kwargs.items() if k in ("can_filters",)}
        super().__init__(channel=self._channel, **kwargs)  # type: ignore[arg-type]

    def fileno(self) -> int:
        return self._sock.fileno()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        frame = pack_frame(msg)
        try:
            with self._send_lock:
                self._sock.sendall(frame)
        except OSError as err:
            raise can.CanOperationError(f"canlink {self._channel}: send failed: {err}") from err

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        buf = self._buf
        end = None if timeout is None else time.monotonic() + timeout
        while len(buf) < FRAME_BYTES:
            wait = None if end is None else max(0.0, end - time.monotonic())
            try:
                ready, _, _ = select.select([self._sock], [], [], wait)
                if not ready:
                    return None, False
                data = self._sock.recv(65536)
            except (OSError, ValueError) as err:
                raise can.CanOperationError(f"canlink {self._channel}: receive failed: {err}") from err
            if not data:
                raise can.CanOperationError(f"canlink {self._channel}: the hub closed the connection")
            buf += data
        msg = unpack_frame(buf, 0, self._channel)
        del buf[:FRAME_BYTES]
        return msg, False

    def shutdown(self) -> None:
        super().shutdown()
        try:
            self._sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self._sock.close()


class CanLinkHub(can.BusABC):
    """The device's end of the link: serves ``host:port``; every frame it sends goes to every
    connected client, every frame a client sends is received here and goes to the others.

    Args:
        port: TCP port to listen on.
        host: address to bind (loopback unless you mean it).

    Raises:
        OSError: the port is taken.
    """

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self._server = socket.create_server((host, port))
        self._server.settimeout(0.2)
        self._clients: list[socket.socket] = []
        self._send_locks: dict[socket.socket, threading.Lock] = {}  # one writer at a time per client
        self._lock = threading.Lock()
        self._rx: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        self._stop = threading.Event()
        self.dropped_clients = 0
        self._channel = f"{host}:{port}"
        self.channel_info = f"canlink hub {self._channel}"
        super().__init__(channel=self._channel)
        self._threads = [threading.Thread(target=self._accept, name=f"canlink-accept-{port}", daemon=True)]
        self._threads[0].start()

    @property
    def clients(self) -> int:
        with self._lock:
            return len(self._clients)

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                sock, _ = self._server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.settimeout(_CLIENT_SEND_TIMEOUT_S)
            with self._lock:
                self._clients.append(sock)
                self._send_locks[sock] = threading.Lock()
            t = threading.Thread(target=self._read, args=(sock,), name=f"canlink-client-{self._channel}", daemon=True)
            t.start()
            self._threads.append(t)

    def _read(self, sock: socket.socket) -> None:
        buf = bytearray()
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([sock], [], [], 0.2)
                if not ready:
                    continue
                data = sock.recv(65536)
            except (OSError, ValueError):
                data = b""
            if not data:
                self._drop(sock, None)
                return
            buf += data
            n = len(buf) // FRAME_BYTES * FRAME_BYTES
            if not n:
                continue
            chunk = bytes(buf[:n])
            del buf[:n]
            for k in range(0, n, FRAME_BYTES):
                self._rx.put(unpack_frame(chunk, k, self._channel))
            self._fan_out(chunk, skip=sock)

    def _fan_out(self, frames: bytes, skip: socket.socket | None = None) -> None:
        with self._lock:
            clients = [(c, self._send_locks[c]) for c in self._clients if c is not skip]
        for client, lock in clients:
            try:
                with lock:  # the device's thread and other clients' readers both write here
                    client.sendall(frames)
            except OSError as err:  # gone, or not reading for a second: off the bus
                self._drop(client, err)

    def _drop(self, sock: socket.socket, err: OSError | None) -> None:
        with self._lock:
            if sock not in self._clients:
                return
            self._clients.remove(sock)
            self._send_locks.pop(sock, None)
            if err is not None:
                self.dropped_clients += 1
        if err is not None:
            _log.warning("canlink hub %s: dropped a client: %s", self._channel, err)
        try:
            sock.close()
        except OSError:
            pass

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._fan_out(pack_frame(msg))

    def send_many(self, msgs: list[can.Message]) -> None:
        """Send several frames in one write per client (a device's feedback burst)."""
        if msgs:
            self._fan_out(b"".join(pack_frame(m) for m in msgs))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            return self._rx.get(timeout=timeout), False
        except queue.Empty:
            return None, False

    def shutdown(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        super().shutdown()
        self._server.close()
        with self._lock:
            clients, self._clients = self._clients, []
            self._send_locks.clear()
        for c in clients:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            c.close()
        for t in self._threads:
            t.join(timeout=1.0)
