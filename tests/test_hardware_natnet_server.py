"""The NatNet server (hardware.mocap.natnet_server) against the project's decoder, a frame built byte
by byte with struct, the motion-capture frames' own conversion, and the ``natnet`` pose source on
loopback (unicast and multicast)."""

from __future__ import annotations

import math
import random
import socket
import struct
import time

import pytest

from hardware.control_loop import build_source
from hardware.mocap import natnet
from hardware.mocap import natnet_server as ns
from hardware.mocap.frames import world_frame


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


BODIES = [
    ns.RigidBody(3, (1.25, 0.1, -0.5), (0.0, 0.2588190451, 0.0, 0.9659258263), True, 0.0004),
    ns.RigidBody(7, (-2.0, 0.05, 3.5), (0.0, 0.0, 0.0, 1.0), False),
]


@pytest.mark.parametrize("version", ns.VERSIONS)
def test_encoder_against_the_decoder(version):
    mid, payload = natnet.split(ns.frame(1234, BODIES, version, exposure=10_000, transmit=10_450, received=10_010))
    assert mid == natnet.NAT_FRAMEOFDATA
    f = natnet.decode_frame(payload, version)
    assert f.number == 1234 and set(f.bodies) == {3, 7}
    for b in BODIES:
        got = f.bodies[b.id]
        assert got.position == tuple(map(f32, b.position)) and got.quat == tuple(map(f32, b.quat))
        assert got.valid == b.valid
    assert (f.stamp_exposure, f.stamp_received, f.stamp_transmit) == (10_000, 10_010, 10_450)
    names, complete = natnet.decode_model_def(
        natnet.split(ns.model_def([("car", 3), ("block", 7)], version))[1], version
    )
    assert names == {"car": 3, "block": 7} and complete
    info = natnet.decode_server_info(natnet.split(ns.server_info(version, 1511, "239.255.42.99"))[1])
    assert info.version[:2] == version and info.clock_hz == ns.CLOCK_HZ and info.data_port == 1511
    assert info.multicast and info.group == "239.255.42.99" and info.application == "pushjax simulator"
    unicast = natnet.decode_server_info(natnet.split(ns.server_info(version, 1511, None))[1])
    assert unicast.multicast is False


def test_a_frame_byte_by_byte():
    """NatNet 4.1 and 3.1 frames of one rigid body, written out field by field."""
    body = ns.RigidBody(5, (1.0, 2.0, 3.0), (0.0, 0.0, 0.6, 0.8), True, 0.001)
    rb = struct.pack("<i", 5) + struct.pack("<fff", 1.0, 2.0, 3.0) + struct.pack("<ffff", 0.0, 0.0, 0.6, 0.8)
    rb += struct.pack("<f", 0.001) + struct.pack("<h", 1)
    assert len(rb) == 38
    empty41 = struct.pack("<ii", 0, 0)  # count 0, size 0
    payload = struct.pack("<i", 99)
    payload += empty41 + empty41  # marker sets, unlabeled markers
    payload += struct.pack("<ii", 1, 38) + rb
    payload += empty41 * 5  # skeletons, assets, labeled markers, force plates, devices
    payload += struct.pack("<II", 0, 0) + struct.pack("<d", 2.5)  # timecode, subframe, timestamp
    payload += struct.pack("<QQQ", 100, 100, 140)  # mid-exposure, received, transmit
    payload += struct.pack("<II", 2, 2**31)  # precision timestamp: 2 s and a half
    payload += struct.pack("<hi", 0, 0)  # parameters, end of data
    expected = struct.pack("<HH", 7, len(payload)) + payload
    assert ns.frame(99, [body], (4, 1), exposure=100, transmit=140, timestamp=2.5) == expected

    old = struct.pack("<i", 99) + struct.pack("<i", 0) * 2 + struct.pack("<i", 1) + rb + struct.pack("<i", 0) * 4
    old += struct.pack("<IIdQQQ", 0, 0, 2.5, 100, 100, 140) + struct.pack("<hi", 0, 0)
    assert (
        ns.frame(99, [body], (3, 1), exposure=100, transmit=140, timestamp=2.5) == struct.pack("<HH", 7, len(old)) + old
    )


@pytest.mark.parametrize("up", ["y", "z"])
def test_world_pose_is_what_the_sources_frames_read_back(up):
    frame = world_frame({"up": up})
    rng = random.Random(4)
    for _ in range(200):
        x, y, th = rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-math.pi, math.pi)
        position, quat = ns.world_pose(x, y, th, up, height=0.07)
        assert position[{"y": 1, "z": 2}[up]] == 0.07
        px, py, pth = frame.planar(position, quat)
        assert (px, py) == pytest.approx((x, y), abs=1e-12)
        assert math.remainder(pth - th, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_encoder_refusals():
    with pytest.raises(ValueError, match="NatNet version 2.9"):
        ns.frame(1, [], (2, 9), 0, 0)
    with pytest.raises(ValueError, match="NUL"):
        ns.model_def([("c\0r", 1)], (4, 1))
    with pytest.raises(ValueError, match="IDs must differ"):
        ns.NatNetServer({"car": 1, "block": 1}, command_port=0)
    with pytest.raises(ValueError, match="up="):
        ns.world_pose(0, 0, 0, up="x")


def _source(server: ns.NatNetServer, **extra):
    return build_source(
        {
            "kind": "natnet",
            "server": "127.0.0.1",
            "local": "127.0.0.1",
            "multicast": None,
            "command_port": server.command_port,
            "data_port": 0,
            "keepalive": 0.1,
            "connect_timeout": 2.0,
            "frame": {"up": "y"},
            "bodies": {"car": {"name": "mushr"}, "block": {"name": "cube"}},
            "max_age": 0.2,
            **extra,
        }
    )


class Serving:
    """Polls ``server`` on a thread of its own (the source's constructor waits for the replies)."""

    def __init__(self, server):
        import threading

        self.server, self.stop = server, threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.stop.is_set():
            self.server.poll()
            time.sleep(0.001)

    def close(self):
        self.stop.set()
        self.thread.join(2)


def _stream(server, src, n, latency, hz=120.0, first=500, skip=()):
    """``n`` frames of a car driving along x (block 0.4 m ahead), each ``latency`` s after its
    exposure; returns the planar poses sent. Reads the source between frames."""
    got, t0 = [], time.monotonic()
    for k in range(n):
        time.sleep(max(0.0, t0 + k / hz - time.monotonic()))
        if k in skip:
            continue
        car, block = (0.3 * k / hz, 0.1, 0.05), (0.3 * k / hz + 0.4, 0.12, -0.2)
        now = time.monotonic()
        bodies = [ns.RigidBody(i, *ns.world_pose(*p, "y", 0.05)) for i, p in ((11, car), (12, block))]
        server.send(first + k, bodies, exposure_mono=now - latency, transmit_mono=now)
        p = src.read(time.time())
        if p is not None:
            got.append(p)
    return got


def test_the_natnet_source_reads_the_server_on_loopback():
    server = ns.NatNetServer({"mushr": 11, "cube": 12}, version=(4, 1), command_port=0)
    serving = Serving(server)
    src = None
    try:
        src = _source(server)
        assert src.ids == {"car": 11, "block": 12} and src.version == (4, 1)
        assert server.counts["connect"] == 1 and server.counts["modeldef"] == 1 and len(server.clients) == 1
        got = _stream(server, src, 120, latency=0.012, skip={60})
        time.sleep(0.05)
        src.read(time.time())
        s = src.summary()
        fields = src.log_fields()
    finally:
        if src is not None:
            src.close()
        serving.close()
        server.close()
    assert len(got) > 100
    for p in got:
        assert p.block[0] - p.car[0] == pytest.approx(0.4, abs=1e-5) and p.block[1:] == pytest.approx(
            (0.12, -0.2), abs=1e-5
        )
    assert s["car"]["dropped"] == 1 and s["car"]["accepted"] == 119 and s["undecodable"] == 0
    assert fields["pose_latency"] == pytest.approx(0.012, abs=1e-5)
    assert server.counts["keepalive"] >= 3  # the unicast client keeps its stream


def test_multicast_and_client_expiry():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:  # a free port for the group's stream
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    group = natnet.MULTICAST_GROUP
    server = ns.NatNetServer({"mushr": 11, "cube": 12}, (3, 1), command_port=0, multicast=group, data_port=port)
    serving = Serving(server)
    src = None
    try:
        try:
            src = _source(server, multicast=group, data_port=port)
        except OSError as e:  # a host without multicast on loopback
            pytest.skip(f"no multicast on loopback here: {e}")
        got = _stream(server, src, 30, latency=0.004)
        assert got and src.version == (3, 1) and src.summary()["frames"] >= 29
    finally:
        if src is not None:
            src.close()
        serving.close()
        server.close()
    lonely = ns.NatNetServer({"a": 1}, command_port=0, client_timeout=0.05)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as client:
            client.sendto(struct.pack("<HH", ns.NAT_CONNECT, 0), ("127.0.0.1", lonely.command_port))
            time.sleep(0.05)
            lonely.poll()
            assert len(lonely.clients) == 1 and client.recv(1024)[:2] == struct.pack("<H", ns.NAT_SERVERINFO)
            time.sleep(0.1)
            lonely.poll()
            assert not lonely.clients and lonely.send(1, [], time.monotonic()) == 0  # expired: no one to send to
    finally:
        lonely.close()


def test_frames_read_in_a_burst_keep_their_own_capture_times():
    """The loop reads its source once a cycle (50 Hz), Motive streams at 120 Hz: frames wait in the
    socket and arrive in twos and threes, each with its own exposure-to-transmit latency. Each keeps
    the capture time of its own stamps (the server clock's offset is the least receive-minus-transmit
    seen), so none is refused as old for a later frame's shorter latency, and the pose handed on is
    as old as it is (it waited in the socket too)."""
    server = ns.NatNetServer({"mushr": 11, "cube": 12}, version=(4, 1), command_port=0)
    serving = Serving(server)
    src = None
    try:
        src = _source(server)
        hz, latencies = 120.0, (0.004, 0.009, 0.006)
        _stream(server, src, 30, latency=0.006)  # read as they come: the offset settles
        reads = []
        t0 = time.monotonic()
        for k in range(60):  # exposures every 1/120 s, each sent after its latency; read every third
            exposure, latency = t0 + k / hz, latencies[k % 3]
            time.sleep(max(0.0, exposure + latency - time.monotonic()))
            car = (0.3 * (30 + k) / hz, 0.1, 0.05)  # on from where the first 30 frames left it
            bodies = [
                ns.RigidBody(i, *ns.world_pose(*p, "y", 0.05)) for i, p in ((11, car), (12, (car[0] + 0.4, 0.1, 0.0)))
            ]
            server.send(530 + k, bodies, exposure_mono=exposure, transmit_mono=time.monotonic())
            if k % 3 == 2:
                time.sleep(0.004)
                reads.append((time.time(), src.read(time.time()), latency))
        s = src.summary()
    finally:
        if src is not None:
            src.close()
        serving.close()
        server.close()
    assert s["car"]["old"] == 0 and s["car"]["accepted"] == 90 and s["car"]["rejected"] == 0, s["car"]
    for wall, p, latency in reads[2:]:
        # the newest frame was exposed at least `latency` s before it was sent, 4 ms before this read
        assert p is not None and latency + 0.002 < wall - p.t < latency + 0.05


def test_the_server_clock_ignores_late_reads_and_follows_drift_and_steps():
    clock = natnet.ServerClock(drift=1e-3, reset=0.2, window=1.0)
    t = 10.0  # the server's transmit time, s; this machine's clock reads t + 90 (+ what waits)
    for _ in range(100):
        t += 0.01
        assert clock.offset(t + 90.0, t) == pytest.approx(90.0)
    read = t + 90.0 + 0.5  # a stall: the next 50 frames are all read at once, half a second late
    burst = [clock.offset(read, t + 0.01 * k) for k in range(1, 51)]
    assert max(burst) == pytest.approx(90.0, abs=1e-3)  # the late reads do not move it (drift only)
    t += 0.5
    for k in range(1, 301):  # this clock runs 500 ppm fast against the server's: followed
        t += 0.01
        drifted = clock.offset(t + 90.0 + 5e-4 * 0.01 * k, t)
    assert drifted == pytest.approx(90.0 + 5e-4 * 3.0, abs=2e-4)
    for _ in range(150):  # this clock was stepped 5 s forward: after a window of such samples, followed
        t += 0.01
        stepped = clock.offset(t + 95.0015, t)
    assert stepped == pytest.approx(95.0015, abs=1e-3)
