"""Byte transports of the robot link: UDP and serial (pyserial), chosen by a URL.

This module owns opening, reading and writing the link's byte pipe; it knows nothing of
MAVLink. Every transport is non-blocking and exposes `fileno` for ``select``. It imports no
rclpy. URLs:

- ``udp://HOST:PORT[?local=PORT]``: client; sends to HOST:PORT and hears only that peer (the
  bridge side). ``local`` binds a fixed local port (default: any).
- ``udpin://HOST:PORT``: server; binds HOST:PORT and answers the sender of the latest datagram
  (the robot side). Nothing is sent before a peer has been heard (counted as drops). Port 0
  binds any free port (`UdpTransport.local_address`).
- ``serial:///dev/ttyUSB0?baud=921600``: a serial port opened with pyserial in raw 8N1 mode at
  any baud rate pyserial accepts (default 921600).
- ``pty://[?baud=921600]``: a new pseudo-terminal pair; this end is the master and
  `PtyTransport.peer_url` is the ``serial://`` URL of the other end (the emulator side of a
  serial test).

A datagram or read returns whatever bytes are available; frames may be split or joined, so
the reader must be a stream parser. A serial write that would block keeps the rest of the
frame in a small backlog and drops whole new frames when the backlog is full, so a frame is
never cut short on the wire.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
import errno
import os
import socket
import tty
from urllib.parse import parse_qs, urlsplit

#: Largest number of datagrams or reads one `recv` drains (keeps one call bounded).
MAX_READS = 256
READ_SIZE = 65536
#: Bytes a serial transport holds back when the line is busy before it drops whole frames.
TX_BACKLOG = 4096
DEFAULT_BAUD = 921600
SCHEMES = ('udp', 'udpin', 'serial', 'pty')


class LinkUrlError(ValueError):
    """A link URL is malformed; the message names the URL and what was expected."""


@dataclass(frozen=True, slots=True)
class LinkUrl:
    """A parsed link URL (see the module docstring)."""

    scheme: str
    host: str = ''
    port: int = 0
    path: str = ''
    baud: int = DEFAULT_BAUD
    local_port: int = 0


def parse_url(url: str) -> LinkUrl:
    """Parse a link URL; raise `LinkUrlError` naming the problem."""
    if not isinstance(url, str) or '://' not in url:
        raise LinkUrlError(f'link url {url!r}: expected scheme://..., one of {SCHEMES}')
    parts = urlsplit(url)
    scheme = parts.scheme
    if scheme not in SCHEMES:
        raise LinkUrlError(f'link url {url!r}: unknown scheme {scheme!r}, expected one of '
                           f'{SCHEMES}')
    allowed = {'udp': {'local'}, 'udpin': set(), 'serial': {'baud'}, 'pty': {'baud'}}[scheme]
    try:
        pairs = parse_qs(parts.query, strict_parsing=bool(parts.query), keep_blank_values=True)
        query = {k: v[-1] for k, v in pairs.items()}
    except ValueError as exc:
        raise LinkUrlError(f'link url {url!r}: bad query {parts.query!r}') from exc
    unknown = sorted(set(query) - allowed)
    if unknown:
        raise LinkUrlError(f'link url {url!r}: unknown option {unknown[0]!r}, expected '
                           f'{sorted(allowed) or "none"}')
    ints = {}
    for key, value in query.items():
        if not value.isdigit() or int(value) <= 0:
            raise LinkUrlError(f'link url {url!r}: option {key}={value!r} must be a positive '
                               'integer')
        ints[key] = int(value)
    if scheme in ('udp', 'udpin'):
        try:
            port = parts.port
        except ValueError as exc:
            raise LinkUrlError(f'link url {url!r}: bad port') from exc
        if not parts.hostname or port is None:
            raise LinkUrlError(f'link url {url!r}: expected {scheme}://HOST:PORT')
        if scheme == 'udp' and port == 0:
            raise LinkUrlError(f'link url {url!r}: a udp client needs the peer port (not 0)')
        if ints.get('local', 0) > 65535:
            raise LinkUrlError(f'link url {url!r}: local port must be <= 65535')
        return LinkUrl(scheme, host=parts.hostname, port=port, local_port=ints.get('local', 0))
    if scheme == 'serial' and (parts.netloc or not parts.path):
        raise LinkUrlError(f'link url {url!r}: expected serial:///path/to/device?baud=N')
    if scheme == 'pty' and (parts.netloc or parts.path):
        raise LinkUrlError(f'link url {url!r}: expected pty:// with no host or path')
    return LinkUrl(scheme, path=parts.path, baud=ints.get('baud', DEFAULT_BAUD))


@dataclass(slots=True)
class TransportStats:
    """Byte and error counters of a transport.

    tx_dropped: frames not sent (no peer yet, socket buffer full, serial backlog full);
    tx_errors / rx_errors: OS errors (e.g. ICMP port unreachable on UDP, EIO on a pty).
    """

    bytes_sent: int = 0
    bytes_received: int = 0
    tx_dropped: int = 0
    tx_errors: int = 0
    rx_errors: int = 0


class Transport(abc.ABC):
    """A non-blocking byte pipe: `send`, `recv`, `close` and `fileno` for select."""

    def __init__(self, description: str) -> None:
        self.description = description
        self.stats = TransportStats()

    @abc.abstractmethod
    def send(self, data: bytes) -> bool:
        """Queue one frame for sending; return False when it was dropped."""

    @abc.abstractmethod
    def recv(self) -> bytes:
        """Return every byte available now (b'' if none); never blocks."""

    @abc.abstractmethod
    def fileno(self) -> int:
        """Return the file descriptor to wait on for readability."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the descriptor (idempotent)."""

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f'<{type(self).__name__} {self.description}>'


class UdpTransport(Transport):
    """UDP over IPv4: a connected client, or a bound server answering the latest sender."""

    def __init__(self, host: str, port: int, listen: bool, local_port: int = 0) -> None:
        super().__init__(f'udp{"in" if listen else ""}://{host}:{port}')
        self.listen = listen
        self.peer: tuple[str, int] | None = None
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setblocking(False)
            if listen:
                self._sock.bind((host, port))
            else:
                self._sock.bind(('', local_port))
                self._sock.connect((host, port))
                self.peer = (host, port)
        except OSError as exc:
            self._sock.close()
            raise OSError(exc.errno, f'cannot open {self.description}: {exc.strerror}') from exc

    @property
    def local_address(self) -> tuple[str, int]:
        """Return the bound (host, port)."""
        return self._sock.getsockname()

    def send(self, data: bytes) -> bool:
        """Send one datagram to the peer; return False when it was dropped."""
        try:
            if not self.listen:
                self._sock.send(data)
            elif self.peer is None:
                self.stats.tx_dropped += 1
                return False
            else:
                self._sock.sendto(data, self.peer)
        except (BlockingIOError, InterruptedError):
            self.stats.tx_dropped += 1
            return False
        except OSError as exc:
            if exc.errno == errno.ENOBUFS:
                self.stats.tx_dropped += 1
            else:
                self.stats.tx_errors += 1
            return False
        self.stats.bytes_sent += len(data)
        return True

    def recv(self) -> bytes:
        """Drain the waiting datagrams; a server adopts the sender of the latest as its peer."""
        chunks = []
        for _ in range(MAX_READS):
            try:
                data, addr = self._sock.recvfrom(READ_SIZE)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self.stats.rx_errors += 1
                break
            if self.listen:
                self.peer = addr
            chunks.append(data)
        out = b''.join(chunks)
        self.stats.bytes_received += len(out)
        return out

    def fileno(self) -> int:
        """Return the socket's descriptor."""
        return self._sock.fileno()

    def close(self) -> None:
        """Close the socket."""
        self._sock.close()


class _FdTransport(Transport):
    """A byte stream on a non-blocking tty descriptor, with a bounded transmit backlog."""

    def __init__(self, description: str, fd: int) -> None:
        super().__init__(description)
        self._fd = fd
        self._backlog = bytearray()
        os.set_blocking(fd, False)

    def send(self, data: bytes) -> bool:
        """Write one frame, or keep it in the backlog; return False when it was dropped."""
        if self._fd < 0:
            self.stats.tx_dropped += 1
            return False
        self._flush()
        if len(self._backlog) + len(data) > TX_BACKLOG:
            self.stats.tx_dropped += 1
            return False
        self._backlog += data
        self._flush()
        return True

    def _flush(self) -> None:
        while self._backlog:
            try:
                n = os.write(self._fd, self._backlog)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self.stats.tx_errors += 1
                self.stats.tx_dropped += 1
                self._backlog.clear()
                return
            self.stats.bytes_sent += n
            del self._backlog[:n]

    def recv(self) -> bytes:
        """Read what is available (and push out any backlog)."""
        if self._fd < 0:
            return b''
        self._flush()
        chunks = []
        for _ in range(MAX_READS):
            try:
                data = os.read(self._fd, READ_SIZE)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                # EIO: the other end of a pty is closed; a serial adapter was unplugged.
                self.stats.rx_errors += 1
                break
            if not data:
                break
            chunks.append(data)
        out = b''.join(chunks)
        self.stats.bytes_received += len(out)
        return out

    def fileno(self) -> int:
        """Return the tty descriptor."""
        return self._fd


class SerialTransport(_FdTransport):
    """A serial port opened with pyserial (raw 8N1, no flow control, exclusive lock)."""

    def __init__(self, path: str, baud: int = DEFAULT_BAUD) -> None:
        import serial

        try:
            self._port = serial.Serial(port=path, baudrate=baud, timeout=0, exclusive=True)
        except (serial.SerialException, ValueError, OSError) as exc:
            raise OSError(errno.EIO, f'cannot open serial://{path}?baud={baud}: {exc}') from exc
        super().__init__(f'serial://{path}?baud={baud}', self._port.fileno())

    def close(self) -> None:
        """Close the port."""
        if self._fd >= 0:
            self._port.close()
            self._fd = -1


class PtyTransport(_FdTransport):
    """The master end of a new pseudo-terminal pair; `peer_url` opens the other end.

    The slave end is put in raw mode and kept open here, so reads on the master do not fail
    while the peer has not opened it yet.
    """

    def __init__(self, baud: int = DEFAULT_BAUD) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        self._slave = slave
        self.slave_path = os.ttyname(slave)
        self.peer_url = f'serial://{self.slave_path}?baud={baud}'
        super().__init__(f'pty://{self.slave_path}', master)

    def close(self) -> None:
        """Close both ends."""
        if self._fd >= 0:
            os.close(self._fd)
            os.close(self._slave)
            self._fd = -1


def open_transport(url: str) -> Transport:
    """Open the transport a link URL names (see the module docstring)."""
    spec = parse_url(url)
    if spec.scheme in ('udp', 'udpin'):
        return UdpTransport(spec.host, spec.port, spec.scheme == 'udpin', spec.local_port)
    if spec.scheme == 'serial':
        return SerialTransport(spec.path, spec.baud)
    return PtyTransport(spec.baud)
