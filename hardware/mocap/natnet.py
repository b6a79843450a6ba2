"""OptiTrack NatNet, direct: the rigid bodies of Motive's UDP stream, decoded here (standard library).

Protocol (NatNet bitstream 3.0 to 4.1, the versions of Motive 2.x and 3.x; 2.x and older are refused):
every datagram is ``message id u16 | payload length u16 | payload``, little-endian. The client sends
requests to the server's command port (1510): ``NAT_CONNECT`` (0) is answered by ``NAT_SERVERINFO``
(1: application name, 256 bytes; server version, 4 bytes; NatNet version, 4 bytes; then, from 3.0,
the high-resolution clock's ticks per second u64, the data port u16, a multicast flag u8 and the
multicast group, 4 bytes), ``NAT_REQUEST_MODELDEF`` (4) by ``NAT_MODELDEF`` (5: the data
descriptions, where rigid bodies give their names and IDs), and a unicast client keeps its stream
with ``NAT_KEEPALIVE`` (10). Frames, ``NAT_FRAMEOFDATA`` (7), arrive on the data port (1511), from the
multicast group (default 239.255.42.99) or unicast. A frame holds, in order: the frame number; marker
sets; unlabeled markers; rigid bodies (each: ID i32, position 3 x f32 m, orientation quaternion
4 x f32 ``(x, y, z, w)``, mean marker error f32, parameters i16 whose bit 0 says tracking is valid);
skeletons; assets (4.1 and later); labeled markers; force plates; devices; and the suffix (timecode,
a f64 timestamp, then the camera mid-exposure, data-received and transmit times in clock ticks). From
4.1 each section's count is followed by its length in bytes, so the decoder skips the sections it
does not need by their lengths; before 4.1 it walks them.

Latency: the transmit time minus the camera mid-exposure time, in ticks over the clock frequency of
the server info, is what Motive spent between the exposure and sending the frame. The capture time
is the exposure stamp on this machine's clock (:class:`ServerClock`: the offset between Motive's
clock and ours is the least receive-minus-transmit time seen, so a frame that waited in the socket,
for the loop's next cycle, keeps its own capture time instead of the time it was read; the
network's own transit, well under a millisecond on a wired LAN, is not included). Frames read
together so stay in their order and spacing. Without the server info (a configured ``version``, no
reply) the receive time stands in and the latency is unknown.

Why not a package: ``natnet`` (PyPI, 0.3.0) decodes the same stream, but prints its warnings to
stdout, which is the control loop's JSON-lines channel, misreads the 4.1 frame suffix, and does not
read the clock frequency, so it cannot give a latency; ``motioncapture`` (the ``motioncapture``
source) reads OptiTrack too, without tracking flags or timestamps. This decoder is small, reads only
what the loop needs, and is tested against a synthetic Motive (``tests/test_hardware_natnet.py``);
it has not met a real Motive here.
"""

from __future__ import annotations

import dataclasses
import math
import socket
import struct
import time
from collections.abc import Mapping

from hardware import udp
from hardware.confio import ConfigError, in_range, require
from hardware.mocap.source import COMMON_FIELDS, RawSample, RigidBodySource, common_options

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_FRAMEOFDATA = 7
NAT_KEEPALIVE = 10
MIN_VERSION = (3, 0)
MAX_DATAGRAM = 65536
RIGID_BODY = struct.Struct("<i3f4ffh")  # id, position, quaternion (x, y, z, w), mean error, params
MULTICAST_GROUP = "239.255.42.99"


class NatNetError(ValueError):
    """A datagram that does not decode (truncated, or a count that runs past its end)."""


class _Reader:
    def __init__(self, data: bytes, offset: int = 0):
        self.data, self.at = memoryview(data), offset

    def take(self, fmt: str | struct.Struct):
        s = fmt if isinstance(fmt, struct.Struct) else struct.Struct("<" + fmt)
        if self.at + s.size > len(self.data):
            raise NatNetError(f"truncated at byte {self.at} (needs {s.size} more of {len(self.data)})")
        values = s.unpack_from(self.data, self.at)
        self.at += s.size
        return values

    def one(self, fmt: str):
        return self.take(fmt)[0]

    def skip(self, n: int) -> None:
        if n < 0 or self.at + n > len(self.data):
            raise NatNetError(f"a length of {n} at byte {self.at} runs past the end ({len(self.data)})")
        self.at += n

    def count(self) -> int:
        n = self.one("i")
        if n < 0 or n > len(self.data):
            raise NatNetError(f"count {n} at byte {self.at - 4} is not possible")
        return n

    def cstring(self) -> str:
        end = bytes(self.data[self.at :]).find(b"\0")
        if end < 0:
            raise NatNetError(f"unterminated string at byte {self.at}")
        text = bytes(self.data[self.at : self.at + end]).decode("utf-8", "replace")
        self.at += end + 1
        return text


def split(datagram: bytes) -> tuple[int, bytes]:
    """``(message id, payload)``; the header's length must fit the datagram."""
    if len(datagram) < 4:
        raise NatNetError("shorter than a header")
    mid, n = struct.unpack_from("<HH", datagram, 0)
    if n > len(datagram) - 4:
        raise NatNetError(f"header says {n} payload bytes, the datagram holds {len(datagram) - 4}")
    # frames of more than 64 KiB wrap the u16 length; take what the datagram holds then
    return mid, bytes(datagram[4:]) if mid == NAT_FRAMEOFDATA else bytes(datagram[4 : 4 + n])


def request(message_id: int, text: str = "") -> bytes:
    """A client request datagram (``text`` NUL-terminated when given)."""
    payload = text.encode() + b"\0" if text else b""
    return struct.pack("<HH", message_id, len(payload)) + payload


@dataclasses.dataclass(frozen=True)
class ServerInfo:
    application: str
    server_version: tuple[int, int, int, int]
    version: tuple[int, int, int, int]  # NatNet bitstream
    clock_hz: int | None = None
    data_port: int | None = None
    multicast: bool | None = None
    group: str | None = None


def decode_server_info(payload: bytes) -> ServerInfo:
    r = _Reader(payload)
    name = bytes(r.take("256s")[0]).split(b"\0")[0].decode("utf-8", "replace")
    server, version = r.take("4B"), r.take("4B")
    if len(payload) - r.at >= 15:
        clock, port, multicast, *group = r.take("QHB4B")
        return ServerInfo(name, server, version, clock or None, port, bool(multicast), ".".join(map(str, group)))
    return ServerInfo(name, server, version)


def _rigid_body_description(r: _Reader, version) -> tuple[str, int]:
    name = r.cstring()
    rid, _parent = r.take("ii")
    r.skip(12)  # offset from the parent
    n = r.count()
    r.skip(16 * n)  # marker offsets (12) and active labels (4)
    if version >= (4, 0):
        for _ in range(n):
            r.cstring()
    return name, rid


def decode_model_def(payload: bytes, version) -> tuple[dict[str, int], bool]:
    """``({rigid-body name: ID}, complete)`` from a MODELDEF payload. Before 4.1 a description of a
    type other than marker set, rigid body or skeleton has no length to skip it by; decoding stops
    there (``complete`` False) with the names found so far."""
    r = _Reader(payload)
    names: dict[str, int] = {}
    for _ in range(r.count()):
        kind = r.one("i")
        if version >= (4, 1):
            size = r.count()
            end = r.at + size
            if kind == 1:
                name, rid = _rigid_body_description(r, version)
                names[name] = rid
            r.at = end
            if end > len(r.data):
                raise NatNetError(f"a description of {size} bytes runs past the end")
            continue
        if kind == 0:  # marker set: name, marker names
            r.cstring()
            for _ in range(r.count()):
                r.cstring()
        elif kind == 1:
            name, rid = _rigid_body_description(r, version)
            names[name] = rid
        elif kind == 2:  # skeleton: name, id, its bones as rigid-body descriptions
            r.cstring()
            r.one("i")
            for _ in range(r.count()):
                _rigid_body_description(r, version)
        else:
            return names, False
    return names, True


@dataclasses.dataclass(frozen=True)
class RigidBodyFrame:
    id: int
    position: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    valid: bool


@dataclasses.dataclass(frozen=True)
class Frame:
    """A decoded frame: ``number``, ``bodies`` {ID: RigidBodyFrame}, ``timestamp`` (s, Motive's clock),
    and the mid-exposure / received / transmit times in clock ticks."""

    number: int
    bodies: dict[int, RigidBodyFrame]
    timestamp: float
    stamp_exposure: int
    stamp_received: int
    stamp_transmit: int


def decode_frame(payload: bytes, version) -> Frame:
    """A FRAMEOFDATA payload of NatNet ``version`` (>= 3.0; see the module docstring)."""
    if tuple(version[:2]) < MIN_VERSION:
        raise NatNetError(f"NatNet {version[0]}.{version[1]} is older than 3.0")
    sized = tuple(version[:2]) >= (4, 1)
    r = _Reader(payload)
    number = r.one("i")

    def section():
        n = r.count()
        return n, (r.count() if sized else None)

    n, size = section()  # marker sets
    if sized:
        r.skip(size)
    else:
        for _ in range(n):
            r.cstring()
            r.skip(12 * r.count())
    n, size = section()  # unlabeled markers
    r.skip(size if sized else 12 * n)
    n, size = section()  # rigid bodies
    if sized and size != n * RIGID_BODY.size:
        raise NatNetError(f"{n} rigid bodies in {size} bytes (expected {n * RIGID_BODY.size})")
    bodies = {}
    for _ in range(n):
        rid, px, py, pz, qx, qy, qz, qw, _err, params = r.take(RIGID_BODY)
        bodies[rid] = RigidBodyFrame(rid, (px, py, pz), (qx, qy, qz, qw), bool(params & 0x01))
    n, size = section()  # skeletons: id, then rigid bodies
    if sized:
        r.skip(size)
    else:
        for _ in range(n):
            r.one("i")
            r.skip(RIGID_BODY.size * r.count())
    if sized:  # assets
        _, size = section()
        r.skip(size)
    n, size = section()  # labeled markers: id, position, size, params, residual
    r.skip(size if sized else 26 * n)
    for _plates_then_devices in range(2):  # id, channels of (frame count, values)
        n, size = section()
        if sized:
            r.skip(size)
            continue
        for _ in range(n):
            r.one("i")
            for _ in range(r.count()):
                r.skip(4 * r.count())
    _tc, _sub, timestamp, exposure, received, transmit = r.take("IIdQQQ")
    return Frame(number, bodies, timestamp, exposure, received, transmit)


class ServerClock:
    """Maps the server's clock (s) onto this machine's wall clock. ``offset(receive, transmit)`` is
    the least ``receive - transmit`` seen: a datagram read late (it waited in the socket while the
    loop was busy) cannot raise it. It rises by at most ``drift`` s per s (the two clocks' drift; a
    falling difference is followed at once), and when every sample of a ``window`` s lies more than
    ``reset`` s above it (this machine's clock was stepped forward) it moves up to their least."""

    def __init__(self, drift: float = 1e-3, reset: float = 0.2, window: float = 1.0):
        self.drift, self.reset, self.window = drift, reset, window
        self._offset: float | None = None
        self._last = 0.0
        self._window_start, self._window_min = 0.0, math.inf

    def offset(self, receive: float, transmit: float) -> float:
        sample = receive - transmit
        if self._offset is None:
            self._offset, self._window_start = sample, receive
        else:
            self._offset = min(sample, self._offset + self.drift * max(0.0, receive - self._last))
        self._window_min = min(self._window_min, sample)
        if receive - self._window_start >= self.window:
            if self._window_min - self._offset > self.reset:
                self._offset = self._window_min
            self._window_start, self._window_min = receive, math.inf
        self._last = receive
        return self._offset


def _parse_version(text, path: str) -> tuple[int, int]:
    ok = isinstance(text, str) and len(text.split(".")) in (2, 3, 4) and all(p.isdigit() for p in text.split("."))
    require(ok, path, f"{text!r} is not a NatNet version like 4.1")
    v = tuple(int(p) for p in text.split("."))[:2]
    require(v >= MIN_VERSION, path, f"{text} is older than 3.0; this decoder reads NatNet 3.0 to 4.x")
    return v


def _address(path: str, value) -> str:
    try:
        socket.inet_aton(value)
        ok = isinstance(value, str) and value.count(".") == 3
    except (OSError, TypeError):
        ok = False
    require(ok, path, f"{value!r} is not an IPv4 address")
    return value


class NatNetSource(RigidBodySource):
    """Rigid bodies from Motive over NatNet (see the module docstring).

    ``server``: Motive's address; ``local``: this machine's address on the capture network (binds the
    data socket, joins the group); ``multicast``: the group, or null for unicast; ``command_port``,
    ``data_port``: Motive's (1510, 1511; ``data_port`` 0 binds a free port, for tests);
    ``version``: the NatNet version (``"4.1"``), used when the server does not answer the connect
    request (a multicast stream with the command channel blocked); ``connect_timeout``: s to wait for
    each reply; ``keepalive``: s between unicast keep-alives. A body without a configured ``id`` is
    looked up by name in the model definitions. Datagrams from any address but ``server`` are dropped
    (``foreign``). NatNet has no authentication: binding a non-loopback ``local`` needs
    ``allow_unauthenticated: true`` (a dedicated capture network)."""

    kind = "natnet"

    def __init__(
        self,
        server: str = udp.LOOPBACK,
        local: str = udp.LOOPBACK,
        multicast: str | None = MULTICAST_GROUP,
        command_port: int = 1510,
        data_port: int = 1511,
        version: str | None = None,
        connect_timeout: float = 2.0,
        keepalive: float = 1.0,
        allow_unauthenticated: bool = False,
        **common,
    ):
        super().__init__(**common)
        self.server = _address("source.server", server)
        self.local = _address("source.local", local)
        if multicast is not None:
            _address("source.multicast", multicast)
            require(socket.inet_aton(multicast)[0] & 0xF0 == 0xE0, "source.multicast", f"{multicast} is not multicast")
        udp.check_port("source.command_port", command_port)
        udp.check_port("source.data_port", data_port)
        in_range("source.connect_timeout", connect_timeout, 0.0, 60.0, lo_open=True)
        in_range("source.keepalive", keepalive, 0.05, 60.0)
        require(isinstance(allow_unauthenticated, bool), "source.allow_unauthenticated", "expected true/false")
        require(
            udp.is_loopback(self.local) or allow_unauthenticated,
            "source.local",
            f"'{local}' is not loopback and NatNet has no authentication: anyone on that network can send "
            "poses; set allow_unauthenticated: true for a dedicated capture network",
        )
        self.multicast = multicast
        self.version = _parse_version(version, "source.version") if version is not None else None
        self.info: ServerInfo | None = None
        self.ids: dict[str, int] = {}  # role: rigid-body ID
        self.counts = {"frames": 0, "old_frames": 0, "foreign": 0, "undecodable": 0, "other": 0}
        self.clock = ServerClock()
        self._last_frame: int | None = None
        self._keepalive = keepalive
        self._next_keepalive = 0.0
        self._command_addr = (self.server, command_port)
        self.cmd = self.data = None
        try:
            self.cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.cmd.bind((self.local if udp.is_loopback(self.local) else "", 0))
            self.cmd.setblocking(False)
            self.data = self._data_socket(data_port)
            self.port = self.data.getsockname()[1]
            self._connect(connect_timeout)
        except BaseException:
            self.close()
            raise

    def _data_socket(self, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # other clients of the group on this host
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        if self.multicast is None:
            s.bind((self.local, port))
        else:
            s.bind(("", port))
            mreq = socket.inet_aton(self.multicast) + socket.inet_aton(self.local)
            s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        s.setblocking(False)
        return s

    def _await(self, message_id: int, timeout: float) -> bytes | None:
        """The payload of the first ``message_id`` from the server within ``timeout`` s (frames that
        arrive meanwhile are kept)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for sock in (self.cmd, self.data):
                for mid, payload in self._datagrams(sock):
                    if mid == message_id:
                        return payload
                    self._handle(mid, payload)
            time.sleep(0.002)
        return None

    def _connect(self, timeout: float) -> None:
        self.cmd.sendto(request(NAT_CONNECT, "Ping"), self._command_addr)
        reply = self._await(NAT_SERVERINFO, timeout)
        if reply is not None:
            self.info = decode_server_info(reply)
            self.version = tuple(self.info.version[:2])
            if self.version < MIN_VERSION:
                raise ConfigError(
                    f"source.server: Motive streams NatNet {self.version[0]}.{self.version[1]}; this decoder "
                    "reads 3.0 to 4.x (set the bitstream version in Motive's streaming pane)"
                )
        elif self.version is None:
            raise OSError(
                f"source.server: no NatNet server answered at {self.server}:{self._command_addr[1]} within "
                f"{timeout:g} s (is Motive streaming? or set source.version for a stream without replies)"
            )
        self.ids = {r: b.id for r, b in self.bodies.items() if b.id is not None}
        if len(self.ids) < len(self.bodies):
            self.cmd.sendto(request(NAT_REQUEST_MODELDEF), self._command_addr)
            reply = self._await(NAT_MODELDEF, timeout)
            if reply is None:
                raise OSError(
                    f"source.bodies: no model definitions from {self.server} within {timeout:g} s; "
                    "give the rigid-body IDs (bodies.car.id, bodies.block.id)"
                )
            names, complete = decode_model_def(reply, self.version)
            for role, body in self.bodies.items():
                if role in self.ids:
                    continue
                note = "" if complete else " (descriptions after an unsupported type were not read; give its id)"
                require(
                    body.name in names,
                    f"source.bodies.{role}.name",
                    f"{body.name!r} is not a rigid body Motive streams; it has {sorted(names)}{note}",
                )
                self.ids[role] = names[body.name]
        self._roles = {rid: role for role, rid in self.ids.items()}

    def _datagrams(self, sock):
        for _ in range(512):
            try:
                data, addr = sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue
            if addr[0] != self.server:
                self.counts["foreign"] += 1
                continue
            try:
                yield split(data)
            except NatNetError:
                self.counts["undecodable"] += 1

    def _handle(self, mid: int, payload: bytes, wall: float | None = None, mono: float | None = None) -> None:
        if mid != NAT_FRAMEOFDATA or self.version is None or not hasattr(self, "_roles"):
            self.counts["other"] += 1
            return
        wall = time.time() if wall is None else wall
        try:
            frame = decode_frame(payload, self.version)
        except NatNetError:
            self.counts["undecodable"] += 1
            return
        if self._last_frame is not None and frame.number <= self._last_frame:
            self.counts["old_frames"] += 1
            return
        if self._last_frame is not None:
            for role in self.ids:
                self.dropped(role, frame.number - self._last_frame - 1)
        self._last_frame = frame.number
        self.counts["frames"] += 1
        capture, sent = None, wall
        clock = self.info.clock_hz if self.info is not None else None
        if clock and frame.stamp_exposure and frame.stamp_transmit >= frame.stamp_exposure:
            latency = (frame.stamp_transmit - frame.stamp_exposure) / clock
            if latency <= 1.0:  # the exposure and the transmit time on our clock
                sent = frame.stamp_transmit / clock + self.clock.offset(wall, frame.stamp_transmit / clock)
                capture = sent - latency
        for role, rid in self.ids.items():
            body = frame.bodies.get(rid)
            if body is None:  # not in this frame: no pose for it
                self.stats[role].count("received")
                self.stats[role].count("invalid")
                continue
            self.ingest(RawSample(role, capture, sent, body.position, body.quat, body.valid), mono)

    def _poll(self) -> None:
        if self.multicast is None and time.monotonic() >= self._next_keepalive:
            udp.send(self.cmd, request(NAT_KEEPALIVE), self._command_addr)
            self._next_keepalive = time.monotonic() + self._keepalive
        for sock in (self.data, self.cmd):  # a unicast server may answer on either
            for mid, payload in self._datagrams(sock):
                self._handle(mid, payload)

    def summary(self, mono: float | None = None) -> dict:
        out = super().summary(mono)
        info = self.info
        out.update(
            self.counts,
            version=".".join(map(str, self.version)) if self.version else None,
            server=info.application if info else None,
            ids=dict(self.ids),
        )
        return out

    def close(self) -> None:
        for s in (self.cmd, self.data):
            if s is not None:
                s.close()


FIELDS = (
    "server",
    "local",
    "multicast",
    "command_port",
    "data_port",
    "version",
    "connect_timeout",
    "keepalive",
    "allow_unauthenticated",
    *COMMON_FIELDS,
)


def build(spec: Mapping) -> NatNetSource:
    """A :class:`NatNetSource` from a ``source`` config mapping (``kind: natnet``)."""
    kw = {k: v for k, v in spec.items() if k in FIELDS and k not in COMMON_FIELDS}
    return NatNetSource(**kw, **common_options(spec))
