"""The car link over real loopback sockets: a fault-injecting proxy (20% loss, duplicates,
reordering, delay, corruption), forged and replayed packets, NaN/inf commands, and a sender killed
with SIGKILL. Every loop is bounded in count and time; only 127.0.0.1 is used."""

import json
import math
import os
import socket
import threading
import time

import pytest

from hardware import udp
from hardware.car import CarServer
from hardware.fault_proxy import FaultProxy, Faults
from hardware.protocol import FLAG_ARM, Command, encode_command
from hardware.receiver import Receiver, ReceiverConfig
from hardware.sender import CommandSender
from hardware.testing import Proc, RecordingAdapter

KEY = b"link-test-key-0123456789"
TIMEOUT = 0.2
# Allowance on top of the watchdog timeout for a stop to show up on a loaded 2-core machine: one
# car tick (10 ms), process scheduling and log flushing. Generous on purpose; the timeout is the spec.
STOP_MARGIN = 0.3
CAR_TICK = 0.01


def stall(times, t0, t1):
    """Longest stretch (s) beyond one tick in which the car side did not run at all between t0 and t1,
    from its tick times. A process that is not scheduled cannot act; such stalls (seen on a shared,
    overloaded machine) are added to the margin, so a car that keeps ticking gets no slack."""
    ts = [t for t in times if t0 <= t <= t1]
    gaps = [b - a for a, b in zip(ts, ts[1:])]
    return max([0.0] + [g - CAR_TICK for g in gaps])


class RecordingReceiver(Receiver):
    """Also keeps every accepted command with the target it produced."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.accepted = []

    def handle(self, data, mono, wall):
        v = super().handle(data, mono, wall)
        if v.accepted:
            self.accepted.append((v.command.seq, self.target_speed, self.target_steer))
        return v


class CarThread:
    """A CarServer on 127.0.0.1:0 in a thread, always stopped by ``close``."""

    def __init__(self, key=KEY, timeout=TIMEOUT, max_age=0.1, tick_hz=100.0, port=0):
        self.sock = udp.bind_udp(udp.LOOPBACK, port)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.port = self.sock.getsockname()[1]
        self.receiver = RecordingReceiver(ReceiverConfig(timeout=timeout, max_age=max_age), key)
        self.adapter = RecordingAdapter()
        self.server = CarServer(self.sock, self.receiver, self.adapter, tick_hz=tick_hz)
        self.thread = threading.Thread(target=self.server.run, kwargs={"duration": 60.0}, daemon=True)
        self.thread.start()

    def close(self):
        self.server.stop_event.set()
        self.thread.join(timeout=5.0)
        self.sock.close()


@pytest.fixture
def car():
    c = CarThread()
    try:
        yield c
    finally:
        c.close()


def legit(seq):
    return 0.6 * math.sin(seq * 0.02), 0.3 * math.cos(seq * 0.017)


def wait_until(cond, timeout, poll=0.01):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(poll)
    return cond()


def check_outputs(adapter, limits):
    for _, speed, steer, stopped in adapter.snapshot():
        assert math.isfinite(speed) and math.isfinite(steer)
        assert abs(speed) <= limits.max_speed and limits.min_steer <= steer <= limits.max_steer
        if stopped:
            assert speed == 0.0


def test_faulty_proxy_with_forged_replayed_and_nan_packets(car):
    """3000 legitimate packets plus attacks through 20% loss, duplicates, reordering, delay and
    corruption: every accepted packet is legitimate and in order; no wrong command is applied."""
    faults = Faults(loss=0.2, duplicate=0.1, reorder=0.1, corrupt=0.05, delay=(0.005, 0.005), reorder_delay=0.03)
    sent = {}
    with FaultProxy((udp.LOOPBACK, car.port), faults, seed=7) as proxy:
        sender = CommandSender(*proxy.address, key=KEY, arm_packets=50)
        other = CommandSender(*proxy.address, key=KEY, arm_packets=0)  # a second sender with the key
        attacker = udp.sender_socket()
        captured = []
        start = time.monotonic()
        try:
            for seq, data in enumerate(sender.opening(), 1):  # straight to the car: a lost opening
                sent[seq] = (0.0, 0.0)  # would void the run; stops, steering 0
                udp.send(attacker, data, (udp.LOOPBACK, car.port))
            assert wait_until(lambda: car.receiver.session == sender.session, 5.0)
            for i in range(3000):
                speed, steer = legit(sender.seq + 1)
                data = sender.packet(speed, steer)
                sent[sender.seq] = (speed, steer)
                captured.append(data)
                udp.send(sender._sock, data, proxy.address)
                if i % 10 == 5:  # attacks: forged, unsigned, replayed, authentic-but-NaN/inf
                    forged = encode_command(
                        Command(sender.seq + 1, time.time(), 0.9, 0.3, FLAG_ARM), b"attacker-key-0123456789"
                    )
                    unsigned = encode_command(Command(sender.seq + 1, time.time(), 0.9, 0.3, FLAG_ARM))
                    replay = captured[max(0, len(captured) - 40)]
                    sender.seq += 1
                    bad = [math.nan, math.inf, -math.inf][i % 3]
                    nan = encode_command(Command(sender.seq, time.time(), bad, 0.1, 0, sender.session), KEY)
                    intruder = other.packet(0.9, 0.3)
                    for d in (forged, unsigned, replay, nan, intruder):
                        udp.send(attacker, d, proxy.address)
                if i % 5 == 0:  # about 1000 packets/s; bounded by the count and this deadline
                    time.sleep(max(0.0, start + i / 1000.0 - time.monotonic()))
                assert time.monotonic() - start < 30.0
            last_send = time.monotonic()
            wait_until(lambda: car.receiver.state == "tripped", 5.0)
        finally:
            attacker.close()
            sender.close()
            other.close()
        counts = dict(proxy.counts)
    rx = car.receiver
    seqs = [s for s, _, _ in rx.accepted]
    assert seqs == sorted(set(seqs)), "accepted sequence numbers must rise strictly"
    wrong = [s for s, v, st in rx.accepted if s not in sent or (v, st) != sent[s]]
    assert wrong == []
    assert len(seqs) > 0.4 * len(sent), (
        dict(rx.counts),
        dict(proxy.counts),
    )  # loss, corruption, reordering and jitter cost the rest
    assert car.adapter.non_finite == 0
    check_outputs(car.adapter, rx.config.limits)
    for reason in ("old_seq", "auth_bad", "auth_missing", "non_finite", "other_session"):
        assert rx.counts[reason] > 0, (reason, dict(rx.counts))
    assert 0.15 < counts["dropped"] / counts["received"] < 0.25
    assert counts["duplicated"] > 0 and counts["reordered"] > 0 and counts["corrupted"] > 0
    # once the stream ends, the watchdog stops the car within the timeout (plus margin) and latches
    assert rx.state == "tripped"
    calls = car.adapter.snapshot()
    stops = [t for t, _, _, stopped in calls if stopped and t > last_send - 0.05]
    slack = stall([t for t, *_ in calls], last_send - TIMEOUT, stops[0] if stops else last_send)
    assert stops and stops[0] - last_send <= TIMEOUT + STOP_MARGIN + slack


def test_a_sender_that_stalls_while_arming_leaves_the_car_tripped_until_a_new_session(car):
    """The trip latches even though the stalled sender's later packets still carry FLAG_ARM; a new
    sender session (an operator restarting the loop) opens with a stop and re-arms."""
    sender = CommandSender(udp.LOOPBACK, car.port, key=KEY, arm_packets=10)
    try:
        for _ in range(3):
            sender.send(0.4, 0.0)
            time.sleep(0.01)
        assert wait_until(lambda: car.receiver.state == "armed", 2.0)
        time.sleep(TIMEOUT + 0.15)  # the controller stalls: the watchdog trips
        assert car.receiver.state == "tripped" and sender.arm_left == 7
        for _ in range(15):  # the rest of the arming packets, then plain ones
            sender.send(0.4, 0.0)
            time.sleep(0.01)
        # the opening stops + 3 + 15
        assert wait_until(lambda: len(car.receiver.accepted) >= CommandSender.OPEN_PACKETS + 18, 2.0)
        assert car.receiver.state == "tripped" and car.adapter.snapshot()[-1][3]
    finally:
        sender.close()
    restarted = CommandSender(udp.LOOPBACK, car.port, key=KEY, arm_packets=10)
    try:
        for _ in range(5):
            restarted.send(0.4, 0.0)
            time.sleep(0.01)
        assert wait_until(lambda: car.receiver.state == "armed" and not car.adapter.snapshot()[-1][3], 2.0)
    finally:
        restarted.stop()
        restarted.close()


def test_watchdog_stops_the_car_between_slow_ticks():
    """With ticks 0.1 s apart the stop still comes about ``timeout`` s after the last command was sent,
    not up to a tick later."""
    slow = CarThread(tick_hz=10.0)
    sender = CommandSender(udp.LOOPBACK, slow.port, key=KEY, arm_packets=3)
    try:
        for _ in range(5):
            sender.send(0.3, 0.0)
            last = time.monotonic()
            time.sleep(0.02)
        assert wait_until(lambda: slow.receiver.state == "tripped", 2.0)
        stop_at = next(t for t, _, _, stopped in slow.adapter.snapshot() if stopped and t > last)
        assert stop_at - last < TIMEOUT + 0.03, stop_at - last
    finally:
        sender.close()
        slow.close()


def test_replayed_packets_rejected_after_acceptance_and_when_stale():
    car = CarThread()
    sock = udp.sender_socket()
    try:
        sender = CommandSender(udp.LOOPBACK, car.port, key=KEY)
        packets = sender.opening()
        for data in packets:
            udp.send(sock, data, (udp.LOOPBACK, car.port))
        for _ in range(20):
            packets.append(sender.packet(0.3, 0.0))
            udp.send(sock, packets[-1], (udp.LOOPBACK, car.port))
            time.sleep(0.005)
        assert wait_until(lambda: len(car.receiver.accepted) >= 15, 5.0)
        n = len(car.receiver.accepted)
        for data in packets:  # immediate replay: old sequence numbers
            udp.send(sock, data, (udp.LOOPBACK, car.port))
        assert wait_until(lambda: car.receiver.counts["old_seq"] >= 15, 5.0)
        assert len(car.receiver.accepted) == n
    finally:
        car.close()
    # a receiver that restarted has no session: the replayed opening began before it started, and
    # the session's other packets belong to no session it follows (they are stale by now, too)
    time.sleep(0.15)
    fresh = CarThread()
    try:
        assert wait_until(lambda: fresh.receiver.started_wall is not None, 5.0)
        for data in packets:
            udp.send(sock, data, (udp.LOOPBACK, fresh.port))
        counts = fresh.receiver.counts
        assert wait_until(lambda: counts["no_session"] >= 15 and counts["before_start"] >= 2, 5.0), dict(counts)
        assert fresh.receiver.accepted == [] and fresh.receiver.state == "disarmed"
    finally:
        fresh.close()
        sock.close()


def test_nan_and_inf_commands_never_reach_the_adapter(car):
    sock = udp.sender_socket()
    try:
        sender = CommandSender(udp.LOOPBACK, car.port, key=KEY, arm_packets=5)
        bad_values = [math.nan, math.inf, -math.inf, -math.nan]
        n_bad = 0
        for i in range(200):
            if i % 2:
                bad = bad_values[i % 4]
                pair = (bad, 0.1) if i % 3 else (0.2, bad)
                udp.send(sock, sender.packet(*pair), (udp.LOOPBACK, car.port))
                n_bad += 1
            else:
                sender.send(0.4, 0.1)
            time.sleep(0.002)
        # loopback UDP may still drop datagrams when the machine is overloaded: wait for most of them
        assert (
            wait_until(lambda: sum(car.receiver.counts.values()) == 200, 5.0)
            or car.receiver.counts["non_finite"] >= n_bad // 2
        ), dict(car.receiver.counts)
        assert wait_until(lambda: car.receiver.state == "tripped", 10.0)
    finally:
        sock.close()
    assert car.receiver.counts["non_finite"] > 0
    assert car.adapter.non_finite == 0
    assert any(not stopped and speed > 0 for _, speed, _, stopped in car.adapter.snapshot())
    check_outputs(car.adapter, car.receiver.config.limits)


def _read_jsonl(path):
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        return []
    rows = []
    for line in lines:
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:  # a line being written
            pass
    return rows


def test_sender_killed_with_sigkill_car_stops_within_timeout(tmp_path):
    """The car process (log adapter) follows a sender process; after SIGKILL of the sender, the car
    applies a stop within the 0.2 s watchdog timeout plus STOP_MARGIN, and stays stopped."""
    log = tmp_path / "car.jsonl"
    cfg = tmp_path / "car.json"
    cfg.write_text(
        json.dumps(
            {
                "port": 0,
                "key_env": "PUSHJAX_TEST_KEY",
                "duration_s": 30,
                "receiver": {"timeout": TIMEOUT},
                "adapter": {"kind": "log", "path": str(log)},
            }
        )
    )
    env = {"PUSHJAX_TEST_KEY": "sigkill-test-key-0123456789"}
    car_proc = Proc(["-m", "hardware.car", "--config", str(cfg)], env=env)
    sender = None
    try:
        port = car_proc.wait_event("listening", 20)["port"]
        sender = Proc(
            [
                "-m",
                "hardware.sender",
                "--port",
                str(port),
                "--speed",
                "0.5",
                "--rate",
                "50",
                "--duration",
                "30",
                "--key-env",
                "PUSHJAX_TEST_KEY",
            ],
            env=env,
        )
        moving = lambda: any(r["speed"] > 0.4 and not r["stopped"] for r in _read_jsonl(log))
        assert wait_until(moving, 20.0), car_proc.stderr()
        time.sleep(0.3)
        sender.popen.kill()  # SIGKILL: no stop packet can be sent
        t_kill = time.monotonic()
        sender.popen.wait(5)
        time.sleep(TIMEOUT + STOP_MARGIN + 0.7)
        rows = _read_jsonl(log)
        car_proc.terminate()
        final = car_proc.wait_event("final", 10)
    finally:
        if sender is not None:
            sender.kill()
        car_proc.kill()
    after = [r for r in rows if r["mono"] > t_kill]
    first_stop = next(r for r in after if r["stopped"])
    assert first_stop["speed"] == 0.0
    slack = stall([r["mono"] for r in rows], t_kill - TIMEOUT, first_stop["mono"])
    assert first_stop["mono"] - t_kill <= TIMEOUT + STOP_MARGIN + slack, slack
    assert all(r["stopped"] and r["speed"] == 0.0 for r in after if r["mono"] >= first_stop["mono"])
    assert final["trips"] == 1 and final["state"] == "tripped"
    assert "sigkill-test-key" not in "".join(car_proc.lines)  # the key is never printed


def test_link_benchmark_runs_end_to_end(tmp_path):
    """A short run of experiments.bench_hardware (it broke once when the receiver's checks grew)."""
    import json

    from experiments import bench_hardware

    assert bench_hardware.main(["--rates", "50", "--duration", "0.5", "--packets", "300", "--out", str(tmp_path)]) in (
        0,
        None,
    )
    out = json.loads((tmp_path / "bench_hardware.json").read_text())
    assert out["control_loop"][0]["cycles"] > 0 and out["control_loop"][0]["car_accepted"] > 0
    assert all(row["accepted"] == row["sent"] for row in out["socket"])  # every queued packet accepted


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((udp.LOOPBACK, 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("arm_packets", [10, 100])
def test_a_car_restarted_inside_the_arming_window_needs_a_new_session(arm_packets):
    """In-process: the car's server stops and a new one binds the same port within a few ms, while
    the old session still sends its arming packets. The new car never arms on them."""
    first = CarThread()
    port = first.port
    sender = CommandSender(udp.LOOPBACK, port, key=KEY, arm_packets=arm_packets)
    second = None
    try:
        for _ in range(3):
            sender.send(0.4, 0.0)
            time.sleep(0.005)
        assert wait_until(lambda: first.receiver.state == "armed", 2.0)
        first.close()
        second = CarThread(port=port)  # as a restarted car process binds it
        assert sender.arm_left > 0
        while sender.arm_left > 0 or sender.seq < arm_packets + 20:
            sender.send(0.4, 0.0)
            time.sleep(0.002)
        assert wait_until(lambda: second.receiver.counts["no_session"] >= 10, 2.0)
        assert second.receiver.state == "disarmed" and second.receiver.accepted == []
        assert all(stopped for *_, stopped in second.adapter.snapshot())
    finally:
        sender.close()
        first.close()
    restarted = CommandSender(udp.LOOPBACK, port, key=KEY, arm_packets=arm_packets)
    try:
        for _ in range(5):
            restarted.send(0.4, 0.0)
            time.sleep(0.01)
        assert wait_until(lambda: second.receiver.state == "armed", 2.0)
    finally:
        restarted.stop()
        restarted.close()
        second.close()


def test_a_sigkilled_car_process_restarted_mid_session_stays_stopped(tmp_path):
    """The issue's trial: the sender CLI arms with 100 packets at 50 Hz; the car process is SIGKILLed
    and restarted on the same port inside that window. The restarted car reports the rejected
    packets (``no_session``) and applies only stops until a new sender session."""
    port = _free_udp_port()
    env = {"PUSHJAX_TEST_KEY": "restart-test-key-0123456789"}

    def start_car(name):
        cfg = tmp_path / f"{name}.json"
        log = tmp_path / f"{name}.jsonl"
        spec = {
            "port": port,
            "key_env": "PUSHJAX_TEST_KEY",
            "duration_s": 30,
            "adapter": {"kind": "log", "path": str(log)},
        }
        cfg.write_text(json.dumps(spec))
        return Proc(["-m", "hardware.car", "--config", str(cfg)], env=env), log

    def sender_proc(duration):
        args = ["-m", "hardware.sender", "--port", str(port), "--speed", "0.5", "--rate", "50"]
        args += ["--duration", str(duration), "--arm-packets", "100", "--key-env", "PUSHJAX_TEST_KEY"]
        return Proc(args, env=env)

    procs = []
    try:
        car, log = start_car("first")
        procs.append(car)
        car.wait_event("listening", 20)
        sender = sender_proc(20)
        procs.append(sender)
        sender.wait_event("sending", 20)
        t_send = time.monotonic()
        moving = lambda: any(r["speed"] > 0.2 and not r["stopped"] for r in _read_jsonl(log))
        assert wait_until(moving, 10.0)
        car.popen.kill()
        t_kill = time.monotonic()
        car.popen.wait(5)
        again, log2 = start_car("second")
        procs.append(again)
        again.wait_event("listening", 20)
        t_up = time.monotonic()
        assert t_up - t_send < 100 / 50 - 0.3, "the restart came after the arming window; the trial says nothing"
        rejected = again.wait_event("rejected", 10)
        assert rejected["reason"] == "no_session" and "session" in rejected["detail"]
        time.sleep(max(0.0, t_send + 100 / 50 + 0.5 - time.monotonic()))  # past the arming window
        rows = _read_jsonl(log2)
        assert rows and all(r["stopped"] and r["speed"] == 0.0 for r in rows)
        # an operator starts the sender again: a new session opens after the restart and arms
        sender.terminate()
        fresh = sender_proc(2)
        procs.append(fresh)
        assert wait_until(lambda: any(not r["stopped"] and r["speed"] > 0.2 for r in _read_jsonl(log2)), 10.0)
        fresh.popen.wait(10)
        again.terminate()
        final = again.wait_event("final", 10)
    finally:
        for p in procs:
            p.kill()
    assert final["counts"]["no_session"] > 20 and final["trips"] == 0 and final["state"] == "disarmed"
    print(f"restart {1e3 * (t_up - t_kill):.0f} ms after SIGKILL")


def test_sigusr1_frees_a_car_whose_session_lost_its_numbers(tmp_path):
    """A session whose numbers jumped out of reach (more than 65536 at once) gets nothing accepted any
    more and the watchdog stops the car; ``kill -USR1`` (an operator) re-arms it on the next valid
    packet, without restarting the car process."""
    import signal

    log = tmp_path / "car.jsonl"
    cfg = tmp_path / "car.json"
    cfg.write_text(json.dumps({"port": 0, "key_env": "PUSHJAX_TEST_KEY", "adapter": {"kind": "log", "path": str(log)}}))
    env = {"PUSHJAX_TEST_KEY": "usr1-test-key-0123456789"}
    car = Proc(["-m", "hardware.car", "--config", str(cfg)], env=env)
    sender = None
    try:
        port = car.wait_event("listening", 20)["port"]
        sender = CommandSender(udp.LOOPBACK, port, key=env["PUSHJAX_TEST_KEY"].encode())
        moving = lambda since: any(
            r["mono"] > since and not r["stopped"] and r["speed"] > 0.2 for r in _read_jsonl(log)
        )
        for _ in range(20):
            sender.send(0.4, 0.0)
            time.sleep(0.02)
        assert wait_until(lambda: moving(0.0), 5.0)
        sender.seq += 100_000  # numbers out of reach: every later packet is a seq_jump
        t_jump = time.monotonic()
        for _ in range(25):
            sender.send(0.4, 0.0)
            time.sleep(0.02)
        assert not moving(t_jump + TIMEOUT + STOP_MARGIN)
        os.kill(car.popen.pid, signal.SIGUSR1)
        t_usr1 = time.monotonic()
        for _ in range(20):
            sender.send(0.4, 0.0)
            time.sleep(0.02)
        assert wait_until(lambda: moving(t_usr1), 5.0)
        sender.stop()
        time.sleep(0.1)
        car.terminate()
        final = car.wait_event("final", 10)
    finally:
        if sender is not None:
            sender.close()
        car.kill()
    assert final["counts"]["seq_jump"] >= 20 and final["trips"] == 1 and final["state"] == "disarmed"
