"""A NatNet server: rigid bodies streamed as OptiTrack Motive streams them, for simulated capture.

The simulator (:mod:`hardware.simulator`) publishes its car and block through this, so the control
loop's ``natnet`` source (:mod:`hardware.mocap.natnet`) reads the simulation with the code it runs
against a real Motive. The encoder here is written from the protocol and shares nothing with that
decoder; ``tests/test_hardware_natnet_server.py`` checks one against the other, and a frame built
byte by byte with ``struct``.

Wire format (NatNet bitstream 3.0 to 4.1, little-endian): ``message id u16 | payload length u16 |
payload``. Replies on the command port: ``NAT_SERVERINFO`` (1) to ``NAT_CONNECT`` (0): application
name (256 bytes, NUL padded), application version (4 bytes), NatNet version (4 bytes), the clock's
ticks per second (u64), the data port (u16), a multicast flag (u8) and the group (4 bytes);
``NAT_MODELDEF`` (5) to ``NAT_REQUEST_MODELDEF`` (4): the count of descriptions, then per
description its type (i32; 1 = rigid body), from 4.1 its size in bytes (i32), and for a rigid body
its name (NUL-terminated), ID, parent ID (-1) and offset (3 x f32), its marker count (0 here) and,
from 4.0, the markers' names. ``NAT_KEEPALIVE`` (10) has no reply. Frames, ``NAT_FRAMEOFDATA`` (7):
the frame number (i32); marker sets, unlabeled markers, rigid bodies, skeletons, assets (from 4.1),
labeled markers, force plates and devices, each a count (i32) followed from 4.1 by its size in
bytes (i32) and its items (only rigid bodies are filled: ID i32, position 3 x f32 m, quaternion
``(x, y, z, w)`` 4 x f32, mean marker error f32, parameters i16 whose bit 0 is "tracking valid");
then the timecode (u32) and its subframe (u32), a timestamp (f64 s), the camera mid-exposure,
data-received and transmit times (u64 clock ticks), from 4.1 a precision timestamp (seconds u32,
fraction u32), parameters (i16) and the end-of-data tag (i32, 0).

Transmission: unicast to every client that sent a connect request or a keep-alive within
``client_timeout`` s (to the address the request came from, as Motive does), or multicast to
``multicast:data_port``. Timestamps: ticks of ``clock_hz`` on the monotonic clock; a frame's
exposure-to-transmit span is the latency the ``natnet`` source reports, so a delayed publisher
passes its capture time as the exposure.

Standard library only (the simulator runs this on the car side of the layering).
"""

from __future__ import annotations

import dataclasses
import math
import socket
import struct
import time
from collections.abc import Iterable, Mapping, Sequence

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_FRAMEOFDATA = 7
NAT_KEEPALIVE = 10
VERSIONS = ((3, 0), (3, 1), (4, 0), (4, 1))
CLOCK_HZ = 10_000_000  # ticks per second of the frames' stamps (Motive reports its own; 10 MHz is usual)
DATA_PORT = 1511
COMMAND_PORT = 1510


def message(message_id: int, payload: bytes) -> bytes:
    """One datagram: the header (id, payload length) and ``payload`` (longer than 65535 bytes: the
    length wraps, as Motive's does for large frames)."""
    return struct.pack("<HH", message_id, len(payload) & 0xFFFF) + payload


def _version(version: Sequence[int]) -> tuple[int, int]:
    v = (int(version[0]), int(version[1]))
    if v not in VERSIONS:
        raise ValueError(
            f"NatNet version {v[0]}.{v[1]}: this encoder writes {', '.join(f'{a}.{b}' for a, b in VERSIONS)}"
        )
    return v


def _cstring(text: str) -> bytes:
    data = text.encode("utf-8")
    if b"\0" in data:
        raise ValueError(f"a NatNet name cannot hold NUL: {text!r}")
    return data + b"\0"


def server_info(
    version: Sequence[int],
    data_port: int = DATA_PORT,
    multicast: str | None = None,
    application: str = "pushjax simulator",
    app_version: Sequence[int] = (1, 0, 0, 0),
    clock_hz: int = CLOCK_HZ,
) -> bytes:
    """The ``NAT_SERVERINFO`` datagram of a server streaming NatNet ``version``."""
    v = _version(version)
    name = application.encode("utf-8")[:255].ljust(256, b"\0")
    group = socket.inet_aton(multicast) if multicast else bytes(4)
    payload = name + bytes([*app_version]) + bytes([v[0], v[1], 0, 0])
    payload += struct.pack("<QHB", int(clock_hz), int(data_port), 1 if multicast else 0) + group
    return message(NAT_SERVERINFO, payload)


def model_def(bodies: Iterable[tuple[str, int]], version: Sequence[int]) -> bytes:
    """The ``NAT_MODELDEF`` datagram describing rigid bodies ``(name, id)`` (no markers)."""
    v = _version(version)
    descriptions = []
    for name, rid in bodies:
        body = _cstring(name) + struct.pack("<ii3f", int(rid), -1, 0.0, 0.0, 0.0) + struct.pack("<i", 0)
        descriptions.append(struct.pack("<i", 1) + (struct.pack("<i", len(body)) if v >= (4, 1) else b"") + body)
    return message(NAT_MODELDEF, struct.pack("<i", len(descriptions)) + b"".join(descriptions))


@dataclasses.dataclass(frozen=True)
class RigidBody:
    """One rigid body of a frame: ``id``, ``position`` (m) and ``quat`` ``(x, y, z, w)`` in the capture
    system's world, ``valid`` (tracked), ``error`` (mean marker error, m)."""

    id: int
    position: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    valid: bool = True
    error: float = 0.0


RIGID_BODY = struct.Struct("<i3f4ffh")


def frame(
    number: int,
    bodies: Iterable[RigidBody],
    version: Sequence[int],
    exposure: int,
    transmit: int,
    received: int | None = None,
    timestamp: float = 0.0,
) -> bytes:
    """A ``NAT_FRAMEOFDATA`` datagram: frame ``number`` holding ``bodies`` and no other data; the
    stamps ``exposure``, ``received`` (default: ``exposure``) and ``transmit`` in clock ticks,
    ``timestamp`` s."""
    v = _version(version)
    sized = v >= (4, 1)

    def section(count: int, items: bytes = b"") -> bytes:
        return struct.pack("<i", count) + (struct.pack("<i", len(items)) if sized else b"") + items

    bodies = list(bodies)
    rigid = b"".join(RIGID_BODY.pack(b.id, *b.position, *b.quat, float(b.error), 1 if b.valid else 0) for b in bodies)
    out = struct.pack("<i", int(number))
    out += section(0)  # marker sets
    out += section(0)  # unlabeled markers
    out += section(len(bodies), rigid)
    out += section(0)  # skeletons
    if sized:
        out += section(0)  # assets
    out += section(0)  # labeled markers
    out += section(0)  # force plates
    out += section(0)  # devices
    received = exposure if received is None else received
    out += struct.pack("<IIdQQQ", 0, 0, float(timestamp), int(exposure), int(received), int(transmit))
    if sized:
        secs = int(timestamp)
        out += struct.pack("<II", secs, int((timestamp - secs) * 2**32) & 0xFFFFFFFF)  # precision timestamp
    out += struct.pack("<hi", 0, 0)  # parameters, end of data
    return message(NAT_FRAMEOFDATA, out)


def world_pose(x: float, y: float, theta: float, up: str = "y", height: float = 0.0):
    """Position and quaternion ``(x, y, z, w)`` of the planar pose ``(x m, y m, theta rad)`` as a
    capture system reports it: ``up="y"`` (Motive's default: planar x is world x, planar y is world
    -z, the heading turns about +y) or ``"z"`` (planar x, y are world x, y; the heading about +z).
    ``height``: m above the floor."""
    s, c = math.sin(0.5 * theta), math.cos(0.5 * theta)
    if up == "y":
        return (x, height, -y), (0.0, s, 0.0, c)
    if up == "z":
        return (x, y, height), (0.0, 0.0, s, c)
    raise ValueError(f"up={up!r} must be 'y' or 'z'")


class NatNetServer:
    """Answers NatNet requests on ``bind:command_port`` (0: a free port, then read ``command_port``)
    and streams frames (see the module docstring). ``bodies``: ``{name: id}`` of the rigid bodies
    the model definitions describe. Call :meth:`poll` often (it answers requests without blocking);
    :meth:`send` streams one frame. ``counts``: requests by kind, frames and datagrams sent."""

    def __init__(
        self,
        bodies: Mapping[str, int],
        version: Sequence[int] = (4, 1),
        bind: str = "127.0.0.1",
        command_port: int = COMMAND_PORT,
        multicast: str | None = None,
        data_port: int = DATA_PORT,
        clock_hz: int = CLOCK_HZ,
        client_timeout: float = 10.0,
        application: str = "pushjax simulator",
    ):
        self.version = _version(version)
        self.bodies = {str(n): int(i) for n, i in bodies.items()}
        if len(set(self.bodies.values())) != len(self.bodies):
            raise ValueError(f"rigid-body IDs must differ: {self.bodies}")
        self.multicast, self.data_port = multicast, int(data_port)
        self.clock_hz, self.client_timeout, self.application = int(clock_hz), float(client_timeout), application
        self.clients: dict[tuple[str, int], float] = {}  # unicast address: monotonic time of its last request
        self.counts = {"connect": 0, "modeldef": 0, "keepalive": 0, "other": 0, "frames": 0, "datagrams": 0}
        self.cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.cmd.bind((bind, int(command_port)))
            self.cmd.setblocking(False)
            self.data.bind((bind, 0))
            self.data.setblocking(False)
            if multicast is not None:
                self.data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(bind))
                self.data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
                self.data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        except BaseException:
            self.close()
            raise
        self.command_port = self.cmd.getsockname()[1]

    def ticks(self, mono: float) -> int:
        """``mono`` (monotonic s) in clock ticks."""
        return int(round(mono * self.clock_hz))

    def poll(self, now: float | None = None) -> None:
        """Answers every request waiting on the command port."""
        now = time.monotonic() if now is None else now
        for _ in range(256):
            try:
                data, addr = self.cmd.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # an ICMP error from an earlier send to a client gone away
                continue
            if len(data) < 4:
                self.counts["other"] += 1
                continue
            mid = struct.unpack_from("<H", data)[0]
            if mid == NAT_CONNECT:
                self.counts["connect"] += 1
                self.clients[addr] = now
                self._reply(
                    server_info(self.version, self.data_port, self.multicast, self.application, clock_hz=self.clock_hz),
                    addr,
                )
            elif mid == NAT_REQUEST_MODELDEF:
                self.counts["modeldef"] += 1
                self._reply(model_def(self.bodies.items(), self.version), addr)
            elif mid == NAT_KEEPALIVE:
                self.counts["keepalive"] += 1
                self.clients[addr] = now
            else:
                self.counts["other"] += 1
        for addr, seen in list(self.clients.items()):
            if now - seen > self.client_timeout:
                del self.clients[addr]

    def _reply(self, datagram: bytes, addr) -> None:
        try:
            self.cmd.sendto(datagram, addr)
        except OSError:  # the client's socket closed meanwhile: nothing to answer
            pass

    def send(
        self, number: int, bodies: Iterable[RigidBody], exposure_mono: float, transmit_mono: float | None = None
    ) -> int:
        """Streams frame ``number`` (captured at ``exposure_mono``, sent now unless ``transmit_mono``
        says otherwise) to the clients or the group; returns the datagrams sent."""
        transmit_mono = time.monotonic() if transmit_mono is None else transmit_mono
        datagram = frame(
            number,
            bodies,
            self.version,
            self.ticks(exposure_mono),
            self.ticks(transmit_mono),
            timestamp=exposure_mono,
        )
        targets = [(self.multicast, self.data_port)] if self.multicast is not None else list(self.clients)
        sent = 0
        for addr in targets:
            try:
                self.data.sendto(datagram, addr)
                sent += 1
            except OSError:  # a full buffer or a vanished client: this frame is lost for it
                pass
        self.counts["frames"] += 1
        self.counts["datagrams"] += sent
        return sent

    def close(self) -> None:
        for s in (self.cmd, self.data):
            s.close()
