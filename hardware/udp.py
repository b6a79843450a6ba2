"""Small UDP helpers shared by the car, the simulator and the control loop (standard library)."""

from __future__ import annotations

import ipaddress
import socket

LOOPBACK = "127.0.0.1"
MAX_DATAGRAM = 2048


def is_loopback(host: str) -> bool:
    """True for loopback addresses and ``localhost``."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_port(field: str, port) -> None:
    """Raises ValueError naming ``field`` unless ``port`` is an integer in [0, 65535]."""
    if not (isinstance(port, int) and not isinstance(port, bool) and 0 <= port <= 65535):
        raise ValueError(f"{field}={port!r} must be a UDP port, an integer in [0, 65535]")


def bind_udp(host: str = LOOPBACK, port: int = 0, fd: int | None = None) -> socket.socket:
    """A non-blocking UDP socket bound to ``host:port`` (port 0: the OS picks one), or the already
    bound socket inherited as file descriptor ``fd`` (socket activation; tests use it to break the
    cycle of who must know whose port first)."""
    if fd is not None:
        sock = socket.socket(fileno=fd)
    else:
        check_port("port", port)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((host, port))
    sock.setblocking(False)
    return sock


def sender_socket() -> socket.socket:
    """An unbound non-blocking UDP socket for sending."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setblocking(False)
    return sock


def drain(sock: socket.socket, limit: int = 256):
    """Yields up to ``limit`` datagrams waiting on a non-blocking socket."""
    for _ in range(limit):
        try:
            data, _addr = sock.recvfrom(MAX_DATAGRAM)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # e.g. ICMP port unreachable surfacing on Linux
            continue
        yield data


def send(sock: socket.socket, data: bytes, addr: tuple[str, int]) -> bool:
    """Sends one datagram; returns False instead of raising when the OS refuses it."""
    try:
        sock.sendto(data, addr)
        return True
    except (OSError, OverflowError):  # OverflowError: a port outside 0..65535
        return False
