"""Senders of the two packet streams: commands (control loop -> car) and poses (mocap -> control loop).

A command sender is one session: a random non-zero 64-bit session id in every packet, numbers from 1.
A session that arms opens with :data:`CommandSender.OPEN_PACKETS` opening stops, so the car takes the
session (a car that restarts later ignores it) and then marks its first ``arm_packets`` commands
with ``FLAG_ARM``. Pose senders number their packets from the wall clock in microseconds, so a
restarted pose sender continues above its previous run.

``python -m hardware.sender --port P [--speed V --steer S --rate HZ --duration S --car-id N
--arm-packets N --key-env NAME | --key-file PATH]`` streams one constant command (bench and field
checks); it opens a session, arms the car with its first packets and sends a stop on exit.
"""

from __future__ import annotations

import argparse
import json
import math
import secrets
import sys
import time

from hardware import protocol, udp
from hardware.keys import load_key
from hardware.signals import on_stop_signals


def time_seq() -> int:
    """A sequence start that rises across restarts: wall clock, microseconds."""
    return int(time.time() * 1e6)


def new_session() -> int:
    """A random non-zero session id (64 bits)."""
    return secrets.randbits(64) or 1


class CommandSender:
    """Encodes and sends commands to car ``car_id`` at ``host:port``, as one session.

    A session that arms (``arm_packets`` > 0) opens with ``OPEN_PACKETS`` stop packets flagged
    ``FLAG_OPEN`` (numbers 1, 2, 3: several, so one lost datagram does not leave the car without the
    session) and then marks its first ``arm_packets`` commands with ``FLAG_ARM``. The opening is what
    lets a new session take over and re-arm a car whose watchdog tripped; a session arms the car at
    most once, so a session that stalls after it opened cannot re-arm it: the car stays stopped until
    an operator starts a new session (a new sender) or re-arms the car (``kill -USR1``). A session
    that never arms (``arm_packets=0``) sends no opening: the car follows it only after ``kill -USR1``.
    """

    MAX_ARM_PACKETS = 1000
    OPEN_PACKETS = 3

    def __init__(
        self,
        host: str,
        port: int,
        key: bytes | None = None,
        arm_packets: int = 10,
        car_id: int = 0,
        session: int | None = None,
    ):
        udp.check_port("port", port)
        if not (
            isinstance(arm_packets, int)
            and not isinstance(arm_packets, bool)
            and 0 <= arm_packets <= self.MAX_ARM_PACKETS
        ):
            raise ValueError(f"arm_packets={arm_packets!r} must be an integer in [0, {self.MAX_ARM_PACKETS}]")
        if not (isinstance(car_id, int) and not isinstance(car_id, bool) and 0 <= car_id <= protocol.MAX_CAR_ID):
            raise ValueError(f"car_id={car_id!r} must be an integer in [0, {protocol.MAX_CAR_ID}]")
        self._addr = (host, int(port))
        self._key = key
        self._sock = udp.sender_socket()
        self.session = new_session() if session is None else int(session)
        self.car_id = car_id
        self.seq = 0
        self.arm_left = arm_packets
        self._opened = arm_packets == 0  # a session that never arms sends no opening
        self.sent = 0

    def _encode(self, speed: float, steer: float, flags: int, send_time: float | None) -> bytes:
        self.seq += 1
        t = time.time() if send_time is None else send_time
        cmd = protocol.Command(self.seq, t, speed, steer, flags, self.session, self.car_id)
        return protocol.encode_command(cmd, self._key)

    def opening(self, steer: float = 0.0) -> list[bytes]:
        """The session's opening packets (stops flagged ``FLAG_OPEN``; they advance the sequence
        number). :meth:`send` sends them before the first command; tests that build their own
        packets with :meth:`packet` send them first."""
        self._opened = True
        return [
            self._encode(0.0, steer, protocol.FLAG_OPEN | protocol.FLAG_STOP, None) for _ in range(self.OPEN_PACKETS)
        ]

    def packet(self, speed: float, steer: float, stop: bool = False, send_time: float | None = None) -> bytes:
        """The next packet's bytes (advances the sequence number)."""
        flags = protocol.FLAG_STOP if stop else 0
        if not stop and self.arm_left > 0:
            flags |= protocol.FLAG_ARM
            self.arm_left -= 1
        return self._encode(speed, steer, flags, send_time)

    def send(self, speed: float, steer: float, stop: bool = False) -> bool:
        """Sends one command (speed m/s, steer rad); ``stop`` sends a latched stop instead. The first
        command of an arming session is preceded by its opening."""
        if not self._opened and not stop:
            for data in self.opening(steer):
                udp.send(self._sock, data, self._addr)
                self.sent += 1
        ok = udp.send(self._sock, self.packet(0.0 if stop else speed, steer, stop), self._addr)
        self.sent += 1
        return ok

    def stop(self, repeats: int = 3) -> None:
        """Sends a latched stop ``repeats`` times (a lost datagram must not keep the car going; the
        watchdog is the last line)."""
        for _ in range(repeats):
            self.send(0.0, 0.0, stop=True)

    def close(self) -> None:
        self._sock.close()


class PoseSender:
    """Encodes and sends motion-capture pose packets to ``host:port``."""

    def __init__(self, host: str, port: int, key: bytes | None = None):
        udp.check_port("port", port)
        self._addr = (host, int(port))
        self._key = key
        self._sock = udp.sender_socket()
        self.seq = time_seq()

    def send(self, car, block, t: float | None = None) -> bool:
        self.seq += 1
        pose = protocol.Pose(self.seq, time.time() if t is None else t, tuple(car), tuple(block))
        return udp.send(self._sock, protocol.encode_pose(pose, self._key), self._addr)

    def close(self) -> None:
        self._sock.close()


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, like the other errors, instead of the usage block
        print(f"sender: error: {message} (see --help)", file=sys.stderr)
        sys.exit(2)


def main(argv=None) -> int:
    p = _Parser(prog="python -m hardware.sender", description=__doc__.splitlines()[0])
    p.add_argument("--host", default=udp.LOOPBACK)
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--speed", type=float, default=0.0, help="m/s")
    p.add_argument("--steer", type=float, default=0.0, help="rad")
    p.add_argument("--rate", type=float, default=50.0, help="packets per second, in (0, 10000]")
    p.add_argument("--duration", type=float, default=10.0, help="s, in (0, 3600]")
    p.add_argument("--car-id", type=int, default=0, help="the car's car_id, in [0, 65535]")
    p.add_argument("--arm-packets", type=int, default=10, help="packets flagged ARM, in [0, 1000]")
    p.add_argument("--key-file")
    p.add_argument("--key-env")
    args = p.parse_args(argv)
    checks = (
        ("--speed", args.speed, math.isfinite(args.speed), "a finite number (m/s)"),
        ("--steer", args.steer, math.isfinite(args.steer), "a finite number (rad)"),
        ("--rate", args.rate, 0 < args.rate <= 10000, "in (0, 10000] packets per second"),
        ("--duration", args.duration, 0 < args.duration <= 3600, "in (0, 3600] s"),
        ("--car-id", args.car_id, 0 <= args.car_id <= protocol.MAX_CAR_ID, f"in [0, {protocol.MAX_CAR_ID}]"),
        (
            "--arm-packets",
            args.arm_packets,
            0 <= args.arm_packets <= CommandSender.MAX_ARM_PACKETS,
            f"in [0, {CommandSender.MAX_ARM_PACKETS}]",
        ),
    )
    for name, value, ok, allowed in checks:  # NaN fails every comparison: it lands here too
        if not ok:
            print(f"sender: error: {name} {value!r} must be {allowed}", file=sys.stderr)
            return 2
    try:
        key = load_key(args.key_file, args.key_env)
        sender = CommandSender(args.host, args.port, key, args.arm_packets, args.car_id)
    except (ValueError, OSError) as e:  # a port out of range, a missing or open key file
        print(f"sender: error: {e}", file=sys.stderr)
        return 2
    running = [True]
    on_stop_signals(lambda: running.__setitem__(0, False))
    period, start = 1.0 / args.rate, time.monotonic()
    k = 0
    print(json.dumps({"event": "sending", "session": f"{sender.session:016x}", "car_id": args.car_id}), flush=True)
    try:
        while running[0] and time.monotonic() - start < args.duration:
            sender.send(args.speed, args.steer)
            k += 1
            time.sleep(max(0.0, start + k * period - time.monotonic()))
    except KeyboardInterrupt:
        pass
    finally:
        sender.stop()
        sender.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
