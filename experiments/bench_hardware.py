"""Benchmark of the car link: control-loop latency at 50 and 100 Hz, and the receiver's packet rate.

Control loop: the simulator (CPU MuJoCo, mocap stream at 100 Hz) and the car-side receiver
(``sim_link`` adapter) run as separate processes, as on the car; the loop runs here with the chosen
controller for ``--duration`` s per rate. Reported per rate: ``cycle`` = pose read + controller +
send (s), ``late`` = wake-up lateness against the schedule (s), ``total`` = slot to command sent
(late + cycle), each as p50 / p99 / max, plus overruns.

Receiver: packets/s through ``Receiver.handle`` (decode, authenticate, sequence, freshness, finite,
clamp), with and without HMAC-SHA256; and over a loopback socket into a receiver thread.

    python -m experiments.bench_hardware --controller pure_pursuit --out results/bench_hardware
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from experiments import _common
from hardware import protocol, udp
from hardware.control_loop import ControlLoop, UdpSink
from hardware.controllers import make_controller
from hardware.poses import MocapSource, wait_for_pose
from hardware.receiver import Receiver, ReceiverConfig
from hardware.sender import CommandSender
from hardware.testing import Proc
from pushjax.cyclelog import CycleLog

KEY_ENV = "PUSHJAX_BENCH_KEY"


def percentiles(xs) -> dict:
    a = np.asarray(xs, dtype=float)
    return {
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "n": int(a.size),
    }


def bench_loop(controller: str, rate: float, duration: float, mjcf: Path, workdir: Path) -> dict:
    """One control-loop run at ``rate`` Hz against simulator and car processes."""
    mocap = MocapSource(port=0, max_age=0.1)
    key = os.urandom(16).hex()
    env = {KEY_ENV: key}
    procs = []
    try:
        sim_cfg = workdir / "sim.json"
        sim_cfg.write_text(
            json.dumps({"mjcf": str(mjcf), "mocap_port": mocap.port, "publish_hz": 100, "duration_s": duration + 30})
        )
        sim = Proc(["-m", "hardware.simulator", "--config", str(sim_cfg)])
        procs.append(sim)
        act_port = sim.wait_event("listening", 60)["port"]
        car_cfg = workdir / "car.json"
        car_cfg.write_text(
            json.dumps(
                {
                    "port": 0,
                    "key_env": KEY_ENV,
                    "duration_s": duration + 30,
                    "adapter": {"kind": "sim_link", "port": act_port},
                }
            )
        )
        car = Proc(["-m", "hardware.car", "--config", str(car_cfg)], env=env)
        procs.append(car)
        car_port = car.wait_event("listening", 60)["port"]
        os.environ[KEY_ENV] = key
        sink = UdpSink(port=car_port, key_env=KEY_ENV)
        log = CycleLog(workdir / f"loop_{controller}_{int(rate)}.jsonl")
        ctrl = make_controller(controller)
        if wait_for_pose(mocap, 10.0) is None:
            raise RuntimeError("no pose from the simulator within 10 s")
        loop = ControlLoop(mocap, sink, ctrl, log, rate, goal=(50.0, 0.0), stop_at_goal=False)
        stats = loop.run(duration)
        log.close()
        sink.close()
        car.terminate()
        sim.terminate()
        car_final = car.wait_event("final", 10)
    finally:
        for p in procs:
            p.kill()
        mocap.close()
    total = [a + b for a, b in zip(loop.lateness, loop.cycle_times)]
    return {
        "controller": controller,
        "rate_hz": rate,
        "duration_s": duration,
        "cycles": stats["cycles"],
        "overruns": stats["overruns"],
        "skipped_slots": stats["skipped_slots"],
        "no_pose_cycles": stats["no_pose_cycles"],
        "cycle_s": percentiles(loop.cycle_times),
        "late_s": percentiles(loop.lateness),
        "total_s": percentiles(total),
        "car_accepted": car_final["counts"].get("ok", 0),
        "car_trips": car_final["trips"],
    }


def bench_receiver(n: int, key) -> dict:
    """Packets/s through Receiver.handle (in-process, injected clocks)."""
    wall0 = 1.7e9

    def flags(i):  # a session: its opening stop, then one arming packet, then plain commands
        return protocol.FLAG_OPEN | protocol.FLAG_STOP if i == 0 else protocol.FLAG_ARM if i == 1 else 0

    packets = [
        protocol.encode_command(protocol.Command(i + 1, wall0 + i * 1e-4, 0.5, 0.1, flags(i)), key) for i in range(n)
    ]
    rx = Receiver(ReceiverConfig(), key)
    t = time.perf_counter()
    for i, data in enumerate(packets):
        rx.handle(data, i * 1e-4, wall0 + i * 1e-4)
    dt = time.perf_counter() - t
    assert rx.counts["ok"] == n, dict(rx.counts)
    return {"packets": n, "authenticated": key is not None, "seconds": dt, "packets_per_s": n / dt}


def bench_socket(n: int, key) -> dict:
    """Packets/s over loopback into a receiver thread (recv + handle), sender in this thread."""
    sock = udp.bind_udp(udp.LOOPBACK, 0)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    rx = Receiver(ReceiverConfig(timeout=10.0, max_age=5.0), key)  # packets queue up: accept them all
    done = threading.Event()
    stamps = []

    def receive():
        import select

        end = time.monotonic() + 60
        while not done.is_set() and time.monotonic() < end:
            r, _, _ = select.select([sock], [], [], 0.05)
            for data in udp.drain(sock, 1024) if r else ():
                rx.handle(data, time.monotonic(), time.time())
                stamps.append(time.perf_counter())

    th = threading.Thread(target=receive, daemon=True)
    th.start()
    sender = CommandSender(udp.LOOPBACK, sock.getsockname()[1], key)
    t0 = time.perf_counter()
    for _ in range(n):
        sender.send(0.5, 0.1)
    time.sleep(0.5)
    done.set()
    th.join(5)
    sock.close()
    sender.close()
    handled = len(stamps)
    span = (stamps[-1] - t0) if stamps else float("nan")
    # sent: n commands and the session's opening stops
    return {
        "sent": sender.sent,
        "handled": handled,
        "accepted": rx.counts["ok"],
        "authenticated": key is not None,
        "seconds": span,
        "packets_per_s": handled / span if stamps else 0.0,
    }


def ms(x: float) -> str:
    return f"{1e3 * x:7.3f}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--controller", action="append", help="controller name (repeatable); default pure_pursuit")
    p.add_argument("--rates", default="50,100", help="control rates, Hz, comma separated")
    p.add_argument("--duration", type=float, default=10.0, help="s per rate")
    p.add_argument("--packets", type=int, default=100_000, help="packets for the receiver rate")
    p.add_argument("--mjcf", help="scene file (default: written with pushjax.sim.scene.build_mjcf)")
    p.add_argument("--out", default="results/bench_hardware")
    args = p.parse_args(argv)
    controllers = args.controller or ["pure_pursuit"]
    rates = [float(r) for r in args.rates.split(",")]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        mjcf = Path(args.mjcf) if args.mjcf else work / "scene.xml"
        if not args.mjcf:
            from pushjax.sim.scene import SceneConfig, build_mjcf

            mjcf.write_text(build_mjcf(SceneConfig()))
        for c in controllers:
            make_controller(c)  # fail early with a clear message
        loops = [bench_loop(c, r, args.duration, mjcf, work) for c in controllers for r in rates]
    receivers = [bench_receiver(args.packets, k) for k in (None, b"bench-key-0123456789abcdef")]
    sockets = [bench_socket(min(args.packets, 20000), k) for k in (None, b"bench-key-0123456789abcdef")]
    result = {
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": sys.version.split()[0]},
        "control_loop": loops,
        "receiver": receivers,
        "socket": sockets,
    }
    path = _common.write_json(out, "bench_hardware", result, quiet=True)
    print("control loop (ms; cycle = pose read + controller + send; late = wake-up lateness; total = both)")
    print(
        f"{'controller':14s} {'Hz':>5s} {'cycles':>7s} {'overrun':>7s}  "
        f"{'cycle p50':>9s} {'p99':>7s} {'max':>7s}  {'late p50':>8s} {'p99':>7s} {'max':>7s}  "
        f"{'total p50':>9s} {'p99':>7s} {'max':>7s}"
    )
    for r in loops:
        c, late, t = r["cycle_s"], r["late_s"], r["total_s"]
        print(
            f"{r['controller']:14s} {r['rate_hz']:5.0f} {r['cycles']:7d} {r['overruns']:7d}  "
            f"{ms(c['p50']):>9s} {ms(c['p99'])} {ms(c['max'])}  "
            f"{ms(late['p50']):>8s} {ms(late['p99'])} {ms(late['max'])}  "
            f"{ms(t['p50']):>9s} {ms(t['p99'])} {ms(t['max'])}"
        )
    print("receiver (packets/s decoded + checked)")
    for r in receivers:
        print(
            f"  in-process {'HMAC' if r['authenticated'] else 'plain':5s} {r['packets_per_s']:12.0f}  "
            f"({r['packets']} packets)"
        )
    for r in sockets:
        print(
            f"  socket     {'HMAC' if r['authenticated'] else 'plain':5s} {r['packets_per_s']:12.0f}  "
            f"({r['handled']} of {r['sent']} handled)"
        )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
