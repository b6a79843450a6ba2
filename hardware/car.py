"""The car-side process: UDP command receiver, watchdog and actuator adapter.

``python -m hardware.car --config FILE.json``. The config (all fields optional)::

    {"bind": "127.0.0.1", "port": 47010, "key_file": null, "key_env": null, "car_id": 0,
     "receiver": {"timeout": 0.2, "max_age": 0.1, "max_future": 0.05,
                  "limits": {"max_speed": 0.93, "min_steer": -0.38, "max_steer": 0.38,
                             "max_accel": 2.5, "max_steer_rate": 3.2}},
     "tick_hz": 100, "duration_s": null, "adapter": {"kind": "log", "path": "car_commands.jsonl"}}

It binds loopback unless told otherwise, and refuses a non-loopback address without a key unless
``allow_unauthenticated`` is true. It follows only packets addressed to its ``car_id`` and only
sender sessions that opened after it started (a restarted car waits for a new session). It prints
JSON lines to stdout: ``listening`` (with the port), ``state`` on every arm / trip / stop,
``rejected`` the first time each rejection reason occurs (with a line saying what it means), and
``final`` (counts per reason) on exit; never the key. An adapter that fails mid-run (its ROS node
or VESC guard ended) ends the car with one ``car: error:`` line and status 3, after the stop it could
still send. SIGTERM / SIGINT stop it (the adapter is left stopped); SIGUSR1 re-arms (the next
packet that passes the checks arms, and its session becomes the car's).
Standard library and numpy only: this module never imports JAX or pushjax.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import select
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from hardware import confio, protocol, udp
from hardware.adapters import Adapter, guarded_apply, make_adapter
from hardware.keys import load_key
from hardware.receiver import REASON_TEXT, Receiver, ReceiverConfig
from hardware.signals import on_stop_signals


@dataclasses.dataclass(frozen=True)
class CarConfig:
    """``bind``/``port``: UDP address of the command stream (port 0: any free port, reported on
    stdout); ``key_file``/``key_env``: the shared HMAC key (unset: unauthenticated); ``car_id``: this
    car's id in [0, 65535], which every packet must name (give each car its own, and its own key);
    ``tick_hz``: output
    and watchdog rate, Hz; ``duration_s``: stop after this long (None: run until signalled);
    ``adapter``: which actuators (see :mod:`hardware.adapters`: ``log``, ``mushr``, ``sim_link``,
    ``mujoco``, and on the real car ``ros`` or ``vesc_serial``). The tick period may be at most half
    the watchdog ``receiver.timeout``, so the output follows commands well within their lifetime."""

    bind: str = udp.LOOPBACK
    port: int = 47010
    key_file: str | None = None
    key_env: str | None = None
    allow_unauthenticated: bool = False
    car_id: int = 0
    receiver: ReceiverConfig = dataclasses.field(default_factory=ReceiverConfig)
    tick_hz: float = 100.0
    duration_s: float | None = None
    adapter: dict = dataclasses.field(default_factory=lambda: {"kind": "log"})

    def check(self, path: str = "") -> None:
        confio.in_range(f"{path}port", self.port, 0, 65535)
        confio.require(
            isinstance(self.car_id, int) and not isinstance(self.car_id, bool), f"{path}car_id", "must be an integer"
        )
        confio.in_range(f"{path}car_id", self.car_id, 0, 65535)
        confio.in_range(f"{path}tick_hz", self.tick_hz, 1.0, 2000.0)
        confio.require(
            self.tick_hz * self.receiver.timeout >= 2.0,
            f"{path}tick_hz",
            f"{self.tick_hz!r} Hz ticks less than twice per watchdog timeout "
            f"(receiver.timeout={self.receiver.timeout!r} s); use at least {2.0 / self.receiver.timeout:g} Hz",
        )
        if self.duration_s is not None:
            confio.in_range(f"{path}duration_s", self.duration_s, 0.0, None, lo_open=True)
        confio.require(isinstance(self.adapter.get("kind"), str), f"{path}adapter.kind", "is required")
        authenticated = bool(self.key_file or self.key_env)
        confio.require_key_off_loopback(f"{path}bind", self.bind, authenticated, self.allow_unauthenticated)


class CarServer:
    """Receives datagrams on ``sock``, feeds the :class:`Receiver`, and applies its output through
    ``adapter`` every ``1 / tick_hz`` s, and also at once when the watchdog expires between two ticks
    (so a stop never waits for the next tick). ``on_event`` gets dicts for state changes and for the
    first rejection of each reason. A receiver without ``started_wall`` gets the time ``run`` starts."""

    def __init__(
        self,
        sock,
        receiver: Receiver,
        adapter: Adapter,
        tick_hz: float = 100.0,
        on_event: Callable[[dict], Any] | None = None,
    ):
        self.sock = sock
        self.receiver = receiver
        self.adapter = adapter
        self.period = 1.0 / tick_hz
        self.on_event = on_event or (lambda e: None)
        self.stop_event = threading.Event()
        self.replaced = 0  # non-finite outputs replaced by a stop (must stay 0)
        self.ticks = 0
        self._reported: set[str] = set()

    def _report(self, verdict) -> None:
        if verdict.accepted or verdict.reason in self._reported:
            return
        self._reported.add(verdict.reason)
        text = REASON_TEXT.get(verdict.reason, "")
        self.on_event({"event": "rejected", "reason": verdict.reason, "detail": text, "wall": time.time()})

    def run(self, duration: float | None = None) -> None:
        """Runs until ``stop_event`` is set or ``duration`` s passed; always leaves the adapter stopped."""
        if self.receiver.started_wall is None:
            self.receiver.started_wall = time.time()
        start = time.monotonic()
        next_tick = start
        state = self.receiver.state
        try:
            while not self.stop_event.is_set():
                now = time.monotonic()
                if duration is not None and now - start >= duration:
                    break
                due = min(next_tick, self.receiver.expires_at() + 1e-4)  # trip without waiting for a tick
                readable, _, _ = select.select([self.sock], [], [], max(0.0, min(due - now, self.period)))
                if readable:
                    for data in udp.drain(self.sock):
                        self._report(self.receiver.handle(data, time.monotonic(), time.time()))
                now = time.monotonic()
                scheduled = now >= next_tick
                if scheduled or now > self.receiver.expires_at():
                    out = self.receiver.tick(now)
                    if not guarded_apply(self.adapter, out.speed, out.steer, out.stopped):
                        self.replaced += 1
                    self.ticks += 1
                    if scheduled:
                        next_tick += self.period
                        if next_tick < now:  # fell behind: do not burst-catch-up
                            next_tick = now + self.period
                if self.receiver.state != state:
                    state = self.receiver.state
                    self.on_event({"event": "state", "state": state, "wall": time.time()})
        finally:
            try:
                guarded_apply(self.adapter, 0.0, self.receiver.steer, True)
            finally:
                self.adapter.close()

    def stats(self) -> dict:
        return {
            "counts": dict(self.receiver.counts),
            "trips": self.receiver.trips,
            "ticks": self.ticks,
            "replaced_non_finite": self.replaced,
            "state": self.receiver.state,
        }


def _emit(event: dict) -> None:
    print(json.dumps(event), flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m hardware.car", description=__doc__.splitlines()[0])
    p.add_argument("--config", metavar="FILE.json", help="car config (defaults when omitted)")
    args = p.parse_args(argv)
    try:
        cfg = confio.load_json(CarConfig, args.config)
        key = load_key(cfg.key_file, cfg.key_env, "car")
        adapter = make_adapter(cfg.adapter)
    except (ValueError, OSError) as e:  # ConfigError and KeyConfigError are ValueErrors
        print(f"car: error: {e}", file=sys.stderr)
        return 2
    try:
        sock = udp.bind_udp(cfg.bind, cfg.port)
    except (ValueError, OSError) as e:  # address in use, not an address of this machine, ...
        adapter.close()
        print(f"car: error: cannot listen on {cfg.bind}:{cfg.port}: {e}", file=sys.stderr)
        return 2
    receiver = Receiver(cfg.receiver, key, cfg.car_id, started_wall=time.time())
    server = CarServer(sock, receiver, adapter, cfg.tick_hz, _emit)
    on_stop_signals(server.stop_event.set)
    signal.signal(signal.SIGUSR1, lambda *_: server.receiver.rearm())
    _emit(
        {
            "event": "listening",
            "port": sock.getsockname()[1],
            "authenticated": key is not None,
            "car_id": cfg.car_id,
            "protocol": protocol.VERSION,
            "adapter": cfg.adapter["kind"],
        }
    )
    try:
        server.run(cfg.duration_s)
    except OSError as e:  # the actuators failed mid-run (a ROS node or VESC guard ended, a port vanished)
        print(f"car: error: {e}", file=sys.stderr)
        return 3
    finally:
        sock.close()
        _emit({"event": "final", **server.stats()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
