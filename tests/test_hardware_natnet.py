"""The ``natnet`` pose source against a synthetic Motive on loopback.

The server here has its own NatNet encoder (written from the protocol description, sharing no code
with :mod:`hardware.mocap.natnet`): it answers the connect and model-definition requests on its
command port, counts keep-alives, and streams frames at 120 Hz in a Y-up world, with every section
of a frame filled (marker sets, unlabeled markers, a skeleton, assets in 4.1, labeled markers, a force
plate, a device) so that the decoder must walk or skip them. The stream drops a frame, loses the
block's tracking for five frames, and throws the car 0.6 m for one frame; the source must deliver the
converted poses, count the drop and the invalid samples, reject the jump, report about 120 Hz and the
4 ms latency the stamps carry, refuse datagrams from another address, and go stale when the stream
stops.
"""

from __future__ import annotations

import math
import socket
import struct
import threading
import time

import pytest

from hardware.confio import ConfigError, from_dict, load_json
from hardware.control_loop import ControlLoopConfig, build_source, run_config
from hardware.mocap import natnet
from pushjax.cyclelog import read_log

CLOCK_HZ = 10_000_000
LATENCY_S = 0.004
IDS = {"wand": 1, "mushr": 3, "block": 7}


# ---- the synthetic server's encoder -------------------------------------------------------------
def cstr(text: str) -> bytes:
    return text.encode() + b"\0"


def message(mid: int, payload: bytes) -> bytes:
    return struct.pack("<HH", mid, len(payload) & 0xFFFF) + payload


def server_info(version, data_port: int, multicast: bool = False) -> bytes:
    name = b"Motive (synthetic)".ljust(256, b"\0")
    group = bytes([239, 255, 42, 99])
    return message(
        1,
        name
        + bytes([3, 1, 0, 0])
        + bytes([*version, 0, 0])
        + struct.pack("<QHB", CLOCK_HZ, data_port, multicast)
        + group,
    )


def rb_description(name: str, rid: int, version, markers: int = 3) -> bytes:
    out = cstr(name) + struct.pack("<ii3f", rid, -1, 0.0, 0.0, 0.0) + struct.pack("<i", markers)
    out += b"".join(struct.pack("<3f", 0.01 * i, 0.02, 0.0) for i in range(markers))
    out += b"".join(struct.pack("<i", i + 1) for i in range(markers))
    if version >= (4, 0):
        out += b"".join(cstr(f"{name}_m{i}") for i in range(markers))
    return out


def model_def(version) -> bytes:
    sets = [(0, cstr("all") + struct.pack("<i", 2) + cstr("a") + cstr("b"))]
    sets += [(1, rb_description(n, i, version)) for n, i in IDS.items()]
    if version >= (4, 1):  # a force plate description: skipped by its length
        sets.insert(1, (3, struct.pack("<i", 9) + cstr("FP-1") + bytes(300)))
    else:  # a skeleton of two bones, walked
        bones = rb_description("hip", 65537, version) + rb_description("knee", 65538, version)
        sets.insert(1, (2, cstr("walker") + struct.pack("<ii", 1, 2) + bones))
    out = struct.pack("<i", len(sets))
    for kind, body in sets:
        out += struct.pack("<i", kind) + (struct.pack("<i", len(body)) if version >= (4, 1) else b"") + body
    return message(5, out)


def rigid_body(rid, pos, quat, valid=True) -> bytes:
    return struct.pack("<i3f4ffh", rid, *pos, *quat, 0.0004, 1 if valid else 0)


def frame(number: int, bodies, version, ticks: int) -> bytes:
    sized = version >= (4, 1)

    def section(count: int, body: bytes) -> bytes:
        return struct.pack("<i", count) + (struct.pack("<i", len(body)) if sized else b"") + body

    out = struct.pack("<i", number)
    out += section(2, cstr("car") + struct.pack("<i", 2) + bytes(24) + cstr("all") + struct.pack("<i", 1) + bytes(12))
    out += section(3, bytes(36))  # unlabeled markers
    out += section(len(bodies), b"".join(rigid_body(*b) for b in bodies))
    out += section(1, struct.pack("<ii", 1, 2) + rigid_body(65537, (0, 1, 0), (0, 0, 0, 1)) * 2)  # skeleton
    if sized:  # one asset: a rigid body (38 bytes) and two markers (26 bytes each)
        asset = struct.pack("<ii", 5, 1) + struct.pack("<i3f4ffh", 1, 0, 0, 0, 0, 0, 0, 1, 0, 0)
        out += section(1, asset + struct.pack("<i", 2) + bytes(52))
    out += section(4, b"".join(struct.pack("<i3ffhf", i, 0, 0, 0, 0.01, 0, 0.0) for i in range(4)))
    plate = struct.pack("<ii", 9, 2) + struct.pack("<i3f", 3, 1, 2, 3) + struct.pack("<i2f", 2, 4, 5)
    out += section(1, plate)  # force plates
    out += section(1, struct.pack("<ii", 4, 1) + struct.pack("<if", 1, 0.5))  # devices
    exposure = ticks
    transmit = ticks + int(LATENCY_S * CLOCK_HZ)
    out += struct.pack("<IIdQQQ", 0, 0, ticks / CLOCK_HZ, exposure, exposure + 1000, transmit)
    if sized:
        out += struct.pack("<II", 0, 0)  # precision timestamp
    out += struct.pack("<hi", 0, 0)  # parameters, end of data
    return message(7, out)


def y_up(x: float, y: float, yaw: float, height: float = 0.05):
    """World position and quaternion (x, y, z, w) of a planar pose in Motive's Y-up frame (planar x =
    world x, planar y = -world z, yaw about +y)."""
    return (x, height, -y), (0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2))


class SyntheticMotive:
    """Command port on loopback (connect, model definitions, keep-alives) and a frame streamer."""

    def __init__(self, version=(4, 1), data_port: int = 0, answer: bool = True):
        self.version, self.data_port, self.answer = version, data_port, answer
        self.cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.cmd.bind(("127.0.0.1", 0))
        self.cmd.settimeout(0.05)
        self.port = self.cmd.getsockname()[1]
        self.out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.requests: list[int] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self):
        while not self._stop.is_set():
            try:
                data, addr = self.cmd.recvfrom(65536)
            except (TimeoutError, OSError):
                continue
            mid = struct.unpack_from("<H", data)[0]
            self.requests.append(mid)
            if not self.answer:
                continue
            if mid == 0:
                self.cmd.sendto(server_info(self.version, self.data_port), addr)
            elif mid == 4:
                self.cmd.sendto(model_def(self.version), addr)

    def stream(self, target, frames: int, hz: float, poses, drop=(), invalid=(), jump=(), start: int = 1000):
        """Sends ``frames`` frames to ``target`` at ``hz``; ``poses(k)`` gives the planar (car, block)."""
        t0 = time.monotonic()
        for k in range(frames):
            wait = t0 + k / hz - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            if k in drop:
                continue
            car, block = poses(k)
            if k in jump:
                car = (car[0] + 0.6, car[1], car[2])
            bodies = [
                (IDS["wand"], (9.0, 1.0, 9.0), (0.0, 0.0, 0.0, 1.0), True),
                (IDS["mushr"], *y_up(*car), True),
                (IDS["block"], *y_up(*block), k not in invalid),
            ]
            ticks = int((start + k / hz) * CLOCK_HZ)
            self.out.sendto(frame(start + k, bodies, self.version, ticks), target)

    def close(self):
        self._stop.set()
        self._thread.join(2)
        self.cmd.close()
        self.out.close()


def planar(k: int, hz: float = 120.0):
    t = k / hz
    car = (0.5 * t, 0.1, 0.05)
    return car, (car[0] + 0.4, 0.12, 0.3)


@pytest.mark.parametrize("version", [(3, 1), (4, 1)])
def test_decoder_reads_every_section_and_the_model_definitions(version):
    bodies = [
        (IDS["mushr"], (1.0, 0.05, -2.0), (0.0, 0.0, 0.0, 1.0), True),
        (IDS["block"], (1.5, 0.05, -2.0), (0.0, 0.1, 0.0, 0.995), False),
    ]
    mid, payload = natnet.split(frame(42, bodies, version, 123_456_789))
    assert mid == natnet.NAT_FRAMEOFDATA
    f = natnet.decode_frame(payload, version)
    assert f.number == 42 and set(f.bodies) == {3, 7}
    assert f.bodies[3].position == pytest.approx((1.0, 0.05, -2.0)) and f.bodies[3].valid
    assert f.bodies[7].quat == pytest.approx((0.0, 0.1, 0.0, 0.995)) and not f.bodies[7].valid
    assert f.stamp_exposure == 123_456_789 and f.stamp_transmit - f.stamp_exposure == LATENCY_S * CLOCK_HZ
    names, complete = natnet.decode_model_def(natnet.split(model_def(version))[1], version)
    assert names == IDS and complete
    info = natnet.decode_server_info(natnet.split(server_info(version, 1511))[1])
    assert info.version[:2] == version and info.clock_hz == CLOCK_HZ and info.data_port == 1511
    for cut in (3, 20, len(payload) // 2, len(payload) - 40):
        with pytest.raises(natnet.NatNetError):
            natnet.decode_frame(payload[:cut], version)
    with pytest.raises(natnet.NatNetError):
        natnet.decode_frame(payload, (2, 9))
    with pytest.raises(natnet.NatNetError):
        natnet.split(b"\x07\x00\xff\xff" + bytes(10))  # a length past the datagram


def _source(server: SyntheticMotive, **extra):
    spec = {
        "kind": "natnet",
        "server": "127.0.0.1",
        "local": "127.0.0.1",
        "multicast": None,
        "command_port": server.port,
        "data_port": 0,
        "keepalive": 0.2,
        "frame": {"up": "y"},
        "bodies": {"car": {"name": "mushr", "offset": [0.1, 0.0, 0.0]}, "block": {"name": "block"}},
        "max_age": 0.1,
        **extra,
    }
    return build_source(spec)


@pytest.mark.parametrize("version", [(3, 1), (4, 1)])
def test_natnet_stream_on_loopback(version):
    server = SyntheticMotive(version)
    src = None
    try:
        src = _source(server)
        assert src.ids == {"car": 3, "block": 7} and src.version == version and src.info.clock_hz == CLOCK_HZ
        hz, n = 120.0, 240
        drop, invalid, jump = {100}, set(range(150, 155)), {200}
        streamer = threading.Thread(
            target=server.stream, args=(("127.0.0.1", src.port), n, hz, planar, drop, invalid, jump), daemon=True
        )
        foreign = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        foreign.bind(("127.0.0.2", 0))  # loopback, but not the server's address
        streamer.start()
        got, fields = [], []
        end = time.monotonic() + 10
        while streamer.is_alive() and time.monotonic() < end:
            p = src.read(time.time())
            if p is not None:
                got.append(p)
            if len(got) == 60:
                foreign.sendto(
                    frame(5000, [(3, (9.0, 0.0, 9.0), (0, 0, 0, 1), True)], version, 0), ("127.0.0.1", src.port)
                )
            if len(got) == 120:
                fields.append(src.log_fields())
            time.sleep(0.01)
        streamer.join(5)
        src.read(time.time())
        final = src.log_fields()
        foreign.close()
        assert len(got) > 100
        for p in got:  # every pose is on the planned track, converted from Y-up, car offset applied
            k = round((p.car[0] - 0.1) / 0.5 * hz)
            car, block = planar(k)
            assert p.car == pytest.approx(
                (car[0] + 0.1 * math.cos(0.05), car[1] + 0.1 * math.sin(0.05), 0.05), abs=2e-6
            )
            kb = round((p.block[0] - 0.4) / 0.5 * hz)
            assert p.block == pytest.approx(planar(kb)[1], abs=2e-6)
        s = src.summary()
        assert s["car"]["dropped"] == 1 and s["block"]["dropped"] == 1
        assert s["block"]["invalid"] == 5 and s["car"]["invalid"] == 0
        assert s["car"]["rejected"] == 1 and s["block"]["rejected"] == 0
        assert s["foreign"] == 1 and s["undecodable"] == 0 and s["old_frames"] == 0
        assert s["car"]["accepted"] == n - 1 - 1 and s["block"]["accepted"] == n - 1 - 5
        assert final["pose_rejected"] == 1 and final["pose_dropped"] == 2 and final["pose_invalid"] == 5
        assert fields and 100.0 <= fields[0]["pose_rate_hz"] <= 125.0
        assert fields[0]["pose_latency"] == pytest.approx(LATENCY_S, abs=1e-6)
        assert natnet.NAT_KEEPALIVE in server.requests  # unicast keeps its stream alive
        time.sleep(0.15)
        assert src.read(time.time()) is None  # the stream stopped: stale after max_age
    finally:
        if src is not None:
            src.close()
        server.close()


def test_natnet_setup_errors_name_the_field():
    server = SyntheticMotive((4, 1))
    try:
        with pytest.raises(ConfigError, match=r"source.bodies.block.name: 'cube' is not a rigid body.*'mushr'"):
            _source(server, bodies={"car": {"name": "mushr"}, "block": {"name": "cube"}})
        # IDs given: no model definitions needed
        src = _source(server, bodies={"car": {"id": 3}, "block": {"id": 7}})
        assert src.ids == {"car": 3, "block": 7}
        src.close()
    finally:
        server.close()
    silent = SyntheticMotive((4, 1), answer=False)
    try:
        with pytest.raises(OSError, match="source.server: no NatNet server answered"):
            _source(silent, connect_timeout=0.2)
        # a stream whose command channel is silent works with a configured version and IDs
        src = _source(silent, connect_timeout=0.2, version="4.1", bodies={"car": {"id": 3}, "block": {"id": 7}})
        try:
            silent.stream(("127.0.0.1", src.port), 5, 200.0, planar)
            end = time.monotonic() + 2
            while src.read(time.time()) is None and time.monotonic() < end:
                time.sleep(0.01)
            assert src.read(time.time()) is not None and src.log_fields()["pose_latency"] is None
        finally:
            src.close()
    finally:
        silent.close()
    for spec, field in (
        ({"server": "motive.local"}, "source.server"),
        ({"multicast": "10.0.0.1"}, "source.multicast"),
        ({"command_port": 70000}, "source.command_port"),
        ({"keepalive": 0}, "source.keepalive"),
    ):
        with pytest.raises(ValueError, match=field):
            build_source({"kind": "natnet", "version": "4.1", **spec})


def test_the_example_config_builds_against_the_synthetic_server():
    cfg = load_json(ControlLoopConfig, "hardware/examples/loop_natnet.json")
    assert cfg.source["kind"] == "natnet" and cfg.source["frame"] == {"up": "y"}
    server = SyntheticMotive((4, 1))
    try:
        spec = {**cfg.source, "server": "127.0.0.1", "local": "127.0.0.1", "multicast": None}
        spec.update(command_port=server.port, data_port=0, allow_unauthenticated=False)
        spec["bodies"] = {**spec["bodies"], "car": {**spec["bodies"]["car"], "name": "mushr"}}
        src = build_source(spec)
        assert src.ids["car"] == 3
        src.close()
    finally:
        server.close()


def test_natnet_multicast_on_loopback():
    """The default transmission: frames to the multicast group, joined on the loopback interface."""
    server = SyntheticMotive((4, 1))
    server.out.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    server.out.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
    server.out.bind(("127.0.0.1", 0))
    try:
        try:
            src = _source(server, multicast=natnet.MULTICAST_GROUP)
        except OSError as e:  # a host without multicast on loopback
            pytest.skip(f"no multicast on loopback here: {e}")
        try:
            server.stream((natnet.MULTICAST_GROUP, src.port), 30, 120.0, planar)
            src.read(time.time())
            p = src.read(time.time())
            assert p is not None and src.summary()["frames"] == 30
            assert natnet.NAT_KEEPALIVE not in server.requests  # multicast needs none
        finally:
            src.close()
    finally:
        server.close()


def test_control_loop_logs_the_natnet_sources_rate_and_latency(tmp_path):
    """run_config end to end: the loop's source is the natnet kind, its rows carry the pose_* columns
    and its final line the per-body summary."""
    server = SyntheticMotive((4, 1))
    cfg = from_dict(
        ControlLoopConfig,
        {
            "rate_hz": 50,
            "duration_s": 10,
            "max_cycles": 50,
            "goal": [5.0, 0.0],
            "pose_wait_s": 5,
            "source": {
                "kind": "natnet",
                "multicast": None,
                "command_port": server.port,
                "data_port": 0,
                "frame": {"up": "y"},
                "bodies": {"car": {"name": "mushr"}, "block": {"name": "block"}},
                "stats_window": 0.25,
            },
            "sink": {"kind": "none"},
            "controller": {"name": "stop"},
            "log": {"path": str(tmp_path / "loop.csv")},
        },
    )
    events, streamers = [], []

    def emit(e):
        events.append(e)
        if e["event"] == "ready":  # the data port is known now: start streaming to it
            target = ("127.0.0.1", e["mocap_port"])
            streamers.append(threading.Thread(target=server.stream, args=(target, 180, 120.0, planar), daemon=True))
            streamers[0].start()

    try:
        stats = run_config(cfg, emit)
    finally:
        for t in streamers:
            t.join(5)
        server.close()
    rows = read_log(tmp_path / "loop.csv")
    posed = [r for r in rows if r["car_x"] is not None]
    assert stats["cycles"] == 50 and len(posed) >= 45
    assert all(r["pose_latency"] == pytest.approx(LATENCY_S, abs=1e-6) for r in posed[10:])
    assert all(100.0 <= r["pose_rate_hz"] <= 140.0 for r in posed[20:]) and posed[-1]["pose_rejected"] == 0
    final = events[-1]
    assert final["event"] == "final" and final["source"]["kind"] == "natnet" and final["source"]["ids"]["car"] == 3
