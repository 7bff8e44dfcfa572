"""Transports: byte pipes between the host and an actuator controller, chosen by URL.

``open_channel(url, role)`` opens one end; ``role`` is ``"host"`` (the engine) or
``"device"`` (the controller, or a simulation of it)::

    sim://NAME                         in-process: a named pair of byte pipes. The host and
                                       device roles open the two ends, in either order, one of
                                       each at a time; re-opening an end after it closed
                                       reconnects (that is how a simulated device comes back).
    serial:///dev/ttyACM0?baud=115200  a serial port through pyserial, exclusive on POSIX; both
                                       roles alike. ``baud`` defaults to 115200.
    udp://HOST:PORT                    host: a socket connected to HOST:PORT. device: bound to
                                       HOST:PORT (PORT 0: any free port; see
                                       ``.local_address``), answering whoever sent the last
                                       datagram; until one arrives its sends are dropped and
                                       counted in ``.dropped_sends``. One datagram per send and
                                       per recv.

``make_pty()`` and ``PtyMasterChannel`` give a simulated device a real pseudo-terminal (POSIX):
the device serves the master fd, the host opens ``serial://<slave path>``.

A channel carries bytes, not messages: ``recv`` returns whatever has arrived (part of a frame,
or several), ``b""`` if nothing came within the timeout; ``hw_bridge.protocol.Decoder``
reassembles frames. One thread may recv while another sends; ``close()`` may come from any
thread: it waits for a recv in progress, which sim and serial cut short and the others finish
within its timeout.

Exceptions (``hw_bridge.errors``), every message naming the URL::

    open_channel()   ChannelError   unknown scheme, bad option, cannot open the port or socket
                     ValueError     role is neither "host" nor "device"
    send(), recv()   ChannelClosed  this end is closed, or the other end is known to be gone:
                                    sim: the other end is not open (send only; recv gives b"")
                                    pty master: nobody has the slave open (send only, likewise)
                                    serial: the device hung up (EIO, or no data when readable)
                                    udp host: nothing listens at HOST:PORT (ICMP unreachable)
                     ChannelError   any other OS or pyserial failure
                     ValueError     recv with a negative or non-finite timeout
    close()          nothing; closing twice is harmless
"""

from __future__ import annotations

import abc
import errno
import math
import os
import select
import socket
import threading
import time
from collections.abc import Callable
from types import TracebackType
from typing import Any, Literal, Self
from urllib.parse import SplitResult, parse_qsl, urlsplit

from .errors import ChannelClosed, ChannelError

__all__ = [
    "Channel",
    "PtyMasterChannel",
    "Role",
    "SerialChannel",
    "SimChannel",
    "UdpChannel",
    "make_pty",
    "open_channel",
    "open_channels",
]

Role = Literal["host", "device"]
_ROLES: tuple[Role, Role] = ("host", "device")
DEFAULT_BAUD = 115_200
_READ_SIZE = 65_536  # at least the largest datagram
# A small datagram costs ~0.8 KiB of socket buffer on Linux, so the default 208 KiB holds only
# ~256 frames; ask for more (the kernel caps the request at net.core.rmem_max).
_UDP_RECEIVE_BUFFER = 4 << 20
# errnos with which a read or write on a tty says the other side has gone
_HANGUP_ERRNOS = frozenset({errno.EIO, errno.ENXIO, errno.ENODEV})

_registry_lock = threading.Lock()
_open: dict[int, Channel] = {}  # by id(); insertion order is opening order


def open_channels() -> list[Channel]:
    """The channels opened and not yet closed, oldest first."""
    with _registry_lock:
        return list(_open.values())


class Channel(abc.ABC):
    """One end of a byte link. Backends fill ``_send``, ``_recv``, ``_close`` (and optionally
    ``_interrupt``); the base class checks state, wraps errors and keeps the registry.

    A backend opens its resource before calling ``Channel.__init__``, so a failed open leaves
    nothing registered.
    """

    def __init__(self, url: str) -> None:
        self.url = url
        self._closed = False
        self._state_lock = threading.Lock()
        self._recv_lock = threading.Lock()  # close() waits on it: no fd closed under a recv
        with _registry_lock:
            _open[id(self)] = self

    @property
    def closed(self) -> bool:
        return self._closed

    def send(self, data: bytes) -> None:
        """Send ``data`` (any number of bytes; one datagram for UDP)."""
        self._check_open()
        try:
            self._send(bytes(data))
        except ChannelError:
            raise
        except OSError as exc:  # pyserial's SerialException is an OSError too
            raise self._failure("send", exc) from exc

    def recv(self, timeout_s: float) -> bytes:
        """Whatever bytes have arrived, waiting up to ``timeout_s`` (s) for the first of them;
        ``b""`` if none came. ``timeout_s=0`` only looks."""
        if not (math.isfinite(timeout_s) and timeout_s >= 0.0):
            raise ValueError(f"{self.url}: timeout_s must be finite and >= 0, not {timeout_s!r}")
        with self._recv_lock:
            self._check_open()
            try:
                return self._recv(timeout_s)
            except ChannelError:
                raise
            except OSError as exc:
                raise self._failure("receive", exc) from exc

    def close(self) -> None:
        with self._state_lock:
            if self._closed:
                return
            self._closed = True
        try:
            self._interrupt()
            with self._recv_lock:
                self._close()
        except OSError:
            pass  # a link that broke cannot be closed more: its resources are released anyway
        finally:
            with _registry_lock:
                _open.pop(id(self), None)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"<{type(self).__name__} {self.url} {state}>"

    def _check_open(self) -> None:
        if self._closed:
            raise ChannelClosed(f"{self.url}: the channel is closed")

    def _failure(self, action: str, exc: OSError) -> ChannelError:
        if self._closed:  # closed by another thread under our feet
            return ChannelClosed(f"{self.url}: closed during {action}")
        return ChannelError(f"{self.url}: {action} failed: {exc}")

    @abc.abstractmethod
    def _send(self, data: bytes) -> None:
        """Send all of ``data``."""

    @abc.abstractmethod
    def _recv(self, timeout_s: float) -> bytes:
        """Block up to ``timeout_s`` for bytes; return them, or ``b""``."""

    @abc.abstractmethod
    def _close(self) -> None:
        """Release the resource. Called once, with no recv in progress."""

    def _interrupt(self) -> None:  # noqa: B027 - optional hook, empty by default
        """Cut short a recv blocked in another thread, if the backend can."""


# --- sim:// -----------------------------------------------------------------------------------

_sim_lock = threading.Lock()  # guards every link and the table of links


class _SimLink:
    """A named pair of byte pipes: ``inbox[role]`` holds the bytes waiting for that end."""

    def __init__(self) -> None:
        self.arrived = threading.Condition(_sim_lock)
        self.inbox: dict[str, bytearray] = {role: bytearray() for role in _ROLES}
        self.ends: dict[str, SimChannel | None] = dict.fromkeys(_ROLES)


_sim_links: dict[str, _SimLink] = {}


class SimChannel(Channel):
    """One end of an in-process ``sim://NAME`` link."""

    def __init__(self, url: str, name: str, role: Role) -> None:
        with _sim_lock:
            link = _sim_links.setdefault(name, _SimLink())
            if link.ends[role] is not None:
                raise ChannelError(f"{url}: the {role} end is already open")
            link.ends[role] = self
            link.inbox[role].clear()  # a new end starts with nothing, like a device after reset
        self._name = name
        self._role: Role = role
        self._peer: Role = "device" if role == "host" else "host"
        self._link = link
        super().__init__(url)

    def _send(self, data: bytes) -> None:
        link = self._link
        with _sim_lock:
            if link.ends[self._peer] is None:
                raise ChannelClosed(f"{self.url}: the {self._peer} end is not open")
            link.inbox[self._peer] += data
            link.arrived.notify_all()

    def _recv(self, timeout_s: float) -> bytes:
        deadline = time.monotonic() + timeout_s
        link = self._link
        inbox = link.inbox[self._role]
        with _sim_lock:
            while not inbox and not self._closed:
                remaining = deadline - time.monotonic()
                if remaining <= 0.0:
                    return b""
                link.arrived.wait(remaining)
            if self._closed:
                raise ChannelClosed(f"{self.url}: closed during receive")
            data = bytes(inbox)
            inbox.clear()
            return data

    def _interrupt(self) -> None:
        with _sim_lock:
            self._link.arrived.notify_all()

    def _close(self) -> None:
        link = self._link
        with _sim_lock:
            link.ends[self._role] = None
            link.inbox[self._role].clear()
            if all(end is None for end in link.ends.values()) and (
                _sim_links.get(self._name) is link
            ):
                del _sim_links[self._name]


# --- serial:// --------------------------------------------------------------------------------


def _hung_up(exc: BaseException) -> bool:
    """Whether a failed tty read or write means the other side has gone."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, OSError) and seen.errno in _HANGUP_ERRNOS:
            return True
        seen = seen.__cause__ or seen.__context__
    # pyserial's word for a tty that polls readable but reads nothing: the device has gone
    return "returned no data" in str(exc)


class SerialChannel(Channel):
    """A serial port through pyserial (``serial://PATH?baud=N``)."""

    def __init__(self, url: str, path: str, baud: int) -> None:
        import serial  # type: ignore[import-untyped]  # lazily: only serial:// needs pyserial

        options = {"exclusive": True} if os.name == "posix" else {}
        try:
            self._port: Any = serial.Serial(path, baudrate=baud, timeout=0.0, **options)
        except (serial.SerialException, ValueError) as exc:
            raise ChannelError(f"{url}: cannot open {path}: {exc}") from exc
        self._timeout = 0.0
        super().__init__(url)

    def _send(self, data: bytes) -> None:
        try:
            self._port.write(data)
        except OSError as exc:
            if _hung_up(exc):
                raise ChannelClosed(f"{self.url}: the device hung up ({exc})") from exc
            raise

    def _recv(self, timeout_s: float) -> bytes:
        port = self._port
        if timeout_s != self._timeout:  # setting it reconfigures the port: only on change
            port.timeout = timeout_s
            self._timeout = timeout_s
        try:
            first: bytes = port.read(1)
            if not first:
                return b""
            waiting: int = port.in_waiting
            return first + port.read(waiting) if waiting else first
        except OSError as exc:
            if _hung_up(exc):
                raise ChannelClosed(f"{self.url}: the device hung up ({exc})") from exc
            raise

    def _interrupt(self) -> None:
        self._port.cancel_read()

    def _close(self) -> None:
        self._port.close()


# --- pseudo-terminals -------------------------------------------------------------------------


def make_pty() -> tuple[int, str]:
    """A new pseudo-terminal, raw: ``(master_fd, slave_path)``. POSIX only.

    The slave fd is closed here; its raw settings stay with the terminal while the master is
    open. Serve the master with ``PtyMasterChannel``; open ``serial://<slave_path>``.
    """
    import tty  # POSIX only

    master, slave = os.openpty()
    try:
        tty.setraw(slave)  # no echo, line editing or CR/LF translation: bytes pass as sent
        path = os.ttyname(slave)
    except BaseException:
        os.close(master)
        raise
    finally:
        os.close(slave)
    return master, path


class PtyMasterChannel(Channel):
    """The master side of a pseudo-terminal from ``make_pty()``; owns and closes ``fd``.

    While nobody has the slave open, recv waits out its timeout and returns ``b""`` (the master
    would report the hang-up at once, and a reader must not spin), and send raises
    ``ChannelClosed``, as a ``sim://`` end does when its other end is closed.
    """

    def __init__(self, fd: int, slave_path: str | None = None) -> None:
        self._fd = fd
        self._poll = select.poll()
        self._poll.register(fd, select.POLLIN)
        super().__init__(f"pty://{slave_path}" if slave_path else f"pty://fd{fd}")

    def _slave_closed(self) -> bool:
        return any(events & select.POLLHUP for _, events in self._poll.poll(0))

    def _send(self, data: bytes) -> None:
        if self._slave_closed():
            raise ChannelClosed(f"{self.url}: nobody has the slave end open")
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view) :]

    def _recv(self, timeout_s: float) -> bytes:
        deadline = time.monotonic() + timeout_s
        if not self._poll.poll(math.ceil(timeout_s * 1000.0)):
            return b""
        try:
            data = os.read(self._fd, _READ_SIZE)
        except OSError as exc:
            if exc.errno != errno.EIO:  # Linux: EIO when no slave is open
                raise
            data = b""
        if not data:
            time.sleep(max(0.0, deadline - time.monotonic()))
        return data

    def _close(self) -> None:
        os.close(self._fd)


# --- udp:// -----------------------------------------------------------------------------------


class UdpChannel(Channel):
    """A UDP socket: connected to HOST:PORT (host role) or bound there (device role)."""

    def __init__(self, url: str, host: str, port: int, role: Role) -> None:
        try:
            family, kind, proto, _, address = socket.getaddrinfo(
                host, port, type=socket.SOCK_DGRAM
            )[0]
            sock = socket.socket(family, kind, proto)
        except OSError as exc:
            raise ChannelError(f"{url}: cannot make a socket for {host}:{port}: {exc}") from exc
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _UDP_RECEIVE_BUFFER)
            if role == "host":
                sock.connect(address)
            else:
                sock.bind(address)
            self.local_address: tuple[str, int] = tuple(sock.getsockname()[:2])
        except OSError as exc:
            sock.close()
            action = "connect to" if role == "host" else "bind"
            raise ChannelError(f"{url}: cannot {action} {host}:{port}: {exc}") from exc
        self._sock = sock
        self._role = role
        # The socket's receive buffer (bytes) the kernel granted: a burst beyond it is dropped.
        self.receive_buffer_bytes: int = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        self.peer_address: tuple[Any, ...] | None = address if role == "host" else None
        self.dropped_sends = 0  # device sends before any datagram told it where to reply
        super().__init__(url)

    def _send(self, data: bytes) -> None:
        if self._role == "host":
            try:
                self._sock.send(data)
            except ConnectionRefusedError as exc:
                raise self._unreachable(exc) from exc
        elif self.peer_address is None:
            self.dropped_sends += 1
        else:
            self._sock.sendto(data, self.peer_address)

    def _recv(self, timeout_s: float) -> bytes:
        if timeout_s > 0.0:  # (only looking: one non-blocking read, no select, each tick)
            ready, _, _ = select.select([self._sock], [], [], timeout_s)
            if not ready:
                return b""
        try:
            if self._role == "host":
                return self._sock.recv(_READ_SIZE, socket.MSG_DONTWAIT)
            data, self.peer_address = self._sock.recvfrom(_READ_SIZE, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return b""
        except ConnectionRefusedError as exc:
            if self._role == "host":
                raise self._unreachable(exc) from exc
            raise
        return data

    def _unreachable(self, exc: OSError) -> ChannelClosed:
        # the kernel's report of an ICMP port-unreachable for an earlier datagram
        return ChannelClosed(f"{self.url}: nothing is listening there ({exc})")

    def _close(self) -> None:
        self._sock.close()


# --- URLs -------------------------------------------------------------------------------------


def _options(url: str, parts: SplitResult, known: tuple[str, ...]) -> dict[str, str]:
    if not parts.query:
        return {}
    try:
        pairs = parse_qsl(parts.query, keep_blank_values=True, strict_parsing=True)
    except ValueError:
        raise ChannelError(f"{url}: malformed query {parts.query!r}") from None
    options: dict[str, str] = {}
    for key, value in pairs:
        if key not in known:
            allowed = ", ".join(known) or "none"
            raise ChannelError(f"{url}: unknown option {key!r} (known: {allowed})")
        if key in options:
            raise ChannelError(f"{url}: option {key!r} given twice")
        options[key] = value
    return options


def _open_sim(url: str, parts: SplitResult, role: Role) -> Channel:
    _options(url, parts, ())
    name = parts.netloc + parts.path
    if not name:
        raise ChannelError(f"{url}: no link name (sim://NAME)")
    return SimChannel(url, name, role)


def _open_serial(url: str, parts: SplitResult, role: Role) -> Channel:
    options = _options(url, parts, ("baud",))
    path = parts.netloc + parts.path  # serial:///dev/ttyACM0, or serial://COM3
    if not path:
        raise ChannelError(f"{url}: no port path (serial:///dev/ttyACM0)")
    text = options.get("baud", str(DEFAULT_BAUD))
    if not (text.isascii() and text.isdigit() and int(text) > 0):
        raise ChannelError(f"{url}: baud={text} is not a positive integer")
    return SerialChannel(url, path, int(text))


def _open_udp(url: str, parts: SplitResult, role: Role) -> Channel:
    _options(url, parts, ())
    try:
        host, port = parts.hostname, parts.port
    except ValueError as exc:
        raise ChannelError(f"{url}: bad port: {exc}") from None
    if not host or port is None or parts.path not in ("", "/"):
        raise ChannelError(f"{url}: expected udp://HOST:PORT")
    if role == "host" and port == 0:
        raise ChannelError(f"{url}: the host role needs the device's port, not 0")
    return UdpChannel(url, host, port, role)


_OPENERS: dict[str, Callable[[str, SplitResult, Role], Channel]] = {
    "sim": _open_sim,
    "serial": _open_serial,
    "udp": _open_udp,
}


def open_channel(url: str, role: Role = "host") -> Channel:
    """Open the ``role`` end of the link at ``url`` (see the module docstring)."""
    if role not in _ROLES:
        raise ValueError(f"role must be 'host' or 'device', not {role!r}")
    try:
        parts = urlsplit(url)
    except ValueError as exc:
        raise ChannelError(f"{url}: not a URL: {exc}") from None
    opener = _OPENERS.get(parts.scheme.lower())
    if opener is None:
        known = ", ".join(f"{scheme}://" for scheme in _OPENERS)
        raise ChannelError(f"{url}: unknown scheme {parts.scheme!r} (known: {known})")
    return opener(url, parts, role)
