"""Senders of the two packet streams: commands (control loop -> car) and poses (mocap -> control loop).

Sequence numbers start from the wall clock in microseconds, so a restarted sender continues above
its previous run and the receiver's replay check keeps working without shared state.

``python -m hardware.sender --port P [--speed V --steer S --rate HZ --duration S --key-env NAME]``
streams one constant command (bench and field checks); it arms the car with its first packets and
sends a stop on exit.
"""

from __future__ import annotations

import argparse
import sys
import time

from hardware import protocol, udp
from hardware.keys import load_key
from hardware.signals import on_stop_signals


def time_seq() -> int:
    """A sequence start that rises across restarts: wall clock, microseconds."""
    return int(time.time() * 1e6)


class CommandSender:
    """Encodes and sends commands to ``host:port``.

    A session that arms (``arm_packets`` > 0) opens with a stop packet and then marks its first
    ``arm_packets`` commands with ``FLAG_ARM`` (several, so one lost packet does not leave the car
    disarmed). The stop is what lets a new session re-arm a car whose watchdog tripped (the receiver
    honours ``FLAG_ARM`` only while disarmed); a session that stalls after it opened cannot, so the
    car stays stopped until an operator restarts the sender or re-arms the car.
    """

    MAX_ARM_PACKETS = 1000

    def __init__(
        self, host: str, port: int, key: bytes | None = None, arm_packets: int = 10, seq_start: int | None = None
    ):
        udp.check_port("port", port)
        if not (
            isinstance(arm_packets, int)
            and not isinstance(arm_packets, bool)
            and 0 <= arm_packets <= self.MAX_ARM_PACKETS
        ):
            raise ValueError(f"arm_packets={arm_packets!r} must be an integer in [0, {self.MAX_ARM_PACKETS}]")
        self._addr = (host, int(port))
        self._key = key
        self._sock = udp.sender_socket()
        self.seq = time_seq() if seq_start is None else int(seq_start)
        self.arm_left = arm_packets
        self._opened = arm_packets == 0  # a session that never arms sends no opening stop
        self.sent = 0

    def packet(self, speed: float, steer: float, stop: bool = False, send_time: float | None = None) -> bytes:
        """The next packet's bytes (advances the sequence number)."""
        self.seq += 1
        flags = protocol.FLAG_STOP if stop else 0
        if not stop and self.arm_left > 0:
            flags |= protocol.FLAG_ARM
            self.arm_left -= 1
        t = time.time() if send_time is None else send_time
        return protocol.encode_command(protocol.Command(self.seq, t, speed, steer, flags), self._key)

    def send(self, speed: float, steer: float, stop: bool = False) -> bool:
        """Sends one command (speed m/s, steer rad); ``stop`` sends a latched stop instead. The first
        command of an arming session is preceded by its opening stop."""
        if not self._opened:
            self._opened = True
            if not stop:
                udp.send(self._sock, self.packet(0.0, steer, stop=True), self._addr)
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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m hardware.sender", description=__doc__.splitlines()[0])
    p.add_argument("--host", default=udp.LOOPBACK)
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--speed", type=float, default=0.0, help="m/s")
    p.add_argument("--steer", type=float, default=0.0, help="rad")
    p.add_argument("--rate", type=float, default=50.0, help="packets per second")
    p.add_argument("--duration", type=float, default=10.0, help="s (bounded: at most 3600)")
    p.add_argument("--key-file")
    p.add_argument("--key-env")
    args = p.parse_args(argv)
    if not 0 < args.rate <= 10000 or not 0 < args.duration <= 3600:
        print("sender: --rate must lie in (0, 10000] and --duration in (0, 3600]", file=sys.stderr)
        return 2
    try:
        sender = CommandSender(args.host, args.port, load_key(args.key_file, args.key_env))
    except (ValueError, OSError) as e:  # a port out of range, a missing or open key file
        print(f"sender: error: {e}", file=sys.stderr)
        return 2
    running = [True]
    on_stop_signals(lambda: running.__setitem__(0, False))
    period, start = 1.0 / args.rate, time.monotonic()
    k = 0
    print('{"event": "sending"}', flush=True)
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
