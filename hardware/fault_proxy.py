"""A fault-injecting UDP proxy for link tests: loss, duplicates, reordering, delay, corruption.

It listens on ``listen`` and forwards each datagram to ``upstream`` (one direction). Per datagram,
with a seeded random generator: drop with probability ``loss``; otherwise flip bytes with probability
``corrupt`` (or truncate it, half of those times), delay it by a uniform ``delay`` s range, hold it an
extra ``reorder_delay`` s with probability ``reorder`` (so later packets overtake it), and send a
second copy with probability ``duplicate``. Loopback addresses only.

``python -m hardware.fault_proxy --listen-port P --upstream-port Q [--loss 0.2 ...]`` runs it standalone.
"""

from __future__ import annotations

import argparse
import dataclasses
import heapq
import itertools
import json
import random
import select
import sys
import threading
import time
from collections import Counter

from hardware import udp


@dataclasses.dataclass(frozen=True)
class Faults:
    """Fault probabilities (each in [0, 1]) and delays (s)."""

    loss: float = 0.2
    duplicate: float = 0.1
    reorder: float = 0.1
    corrupt: float = 0.05
    delay: tuple[float, float] = (0.0, 0.01)
    reorder_delay: float = 0.03

    def check(self) -> None:
        for name in ("loss", "duplicate", "reorder", "corrupt"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"faults.{name}={v} must lie in [0, 1]")
        lo, hi = self.delay
        if not 0.0 <= lo <= hi <= 5.0:
            raise ValueError(f"faults.delay={self.delay} must satisfy 0 <= lo <= hi <= 5 s")
        if not 0.0 <= self.reorder_delay <= 5.0:
            raise ValueError(f"faults.reorder_delay={self.reorder_delay} must lie in [0, 5] s")


class FaultProxy:
    """Runs in a daemon thread between :meth:`start` and :meth:`stop` (or for ``max_duration`` s)."""

    def __init__(
        self,
        upstream: tuple[str, int],
        faults: Faults = Faults(),
        seed: int = 0,
        listen: tuple[str, int] = (udp.LOOPBACK, 0),
        max_duration: float = 120.0,
    ):
        faults.check()
        for host in (upstream[0], listen[0]):
            if not udp.is_loopback(host):
                raise ValueError(f"fault proxy: '{host}' is not a loopback address")
        self.faults = faults
        self.upstream = upstream
        self.max_duration = max_duration
        self._rng = random.Random(seed)
        self._in = udp.bind_udp(*listen)
        self._out = udp.sender_socket()
        self.address = self._in.getsockname()
        self._queue: list = []
        self._order = itertools.count()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.counts: Counter = Counter()

    def start(self) -> FaultProxy:
        self._thread = threading.Thread(target=self._run, name="fault-proxy", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._in.close()
        self._out.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def _corrupt(self, data: bytes) -> bytes:
        rng = self._rng
        if len(data) > 1 and rng.random() < 0.5:
            return data[: rng.randrange(len(data))]
        buf = bytearray(data)
        for _ in range(rng.randint(1, 3)):
            i = rng.randrange(len(buf))
            buf[i] ^= 1 << rng.randrange(8)
        return bytes(buf)

    def _schedule(self, data: bytes, now: float) -> None:
        f, rng = self.faults, self._rng
        self.counts["received"] += 1
        if rng.random() < f.loss:
            self.counts["dropped"] += 1
            return
        if rng.random() < f.corrupt:
            data = self._corrupt(data)
            self.counts["corrupted"] += 1
        release = now + rng.uniform(*f.delay)
        if rng.random() < f.reorder:
            release += f.reorder_delay
            self.counts["reordered"] += 1
        heapq.heappush(self._queue, (release, next(self._order), data))
        if rng.random() < f.duplicate:
            heapq.heappush(self._queue, (release + rng.uniform(*f.delay), next(self._order), data))
            self.counts["duplicated"] += 1

    def _run(self) -> None:
        end = time.monotonic() + self.max_duration
        while not self._stop.is_set() and time.monotonic() < end:
            now = time.monotonic()
            wait = 0.005 if not self._queue else max(0.0, min(0.005, self._queue[0][0] - now))
            try:
                readable, _, _ = select.select([self._in], [], [], wait)
            except (OSError, ValueError):
                return
            now = time.monotonic()
            if readable:
                for data in udp.drain(self._in):
                    self._schedule(data, now)
            while self._queue and self._queue[0][0] <= now:
                _, _, data = heapq.heappop(self._queue)
                udp.send(self._out, data, self.upstream)
                self.counts["forwarded"] += 1


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m hardware.fault_proxy", description=__doc__.splitlines()[0])
    p.add_argument("--listen-port", type=int, required=True)
    p.add_argument("--upstream-port", type=int, required=True)
    p.add_argument("--duration", type=float, default=60.0, help="s")
    for name, default in (("loss", 0.2), ("duplicate", 0.1), ("reorder", 0.1), ("corrupt", 0.05)):
        p.add_argument(f"--{name}", type=float, default=default)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    faults = Faults(a.loss, a.duplicate, a.reorder, a.corrupt)
    proxy = FaultProxy((udp.LOOPBACK, a.upstream_port), faults, a.seed, (udp.LOOPBACK, a.listen_port), a.duration)
    proxy.start()
    try:
        proxy._thread.join(a.duration + 1.0)
    except KeyboardInterrupt:
        pass
    finally:
        proxy.stop()
        print(json.dumps(dict(proxy.counts)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
