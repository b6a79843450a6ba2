"""Vicon, Qualisys, VRPN and OptiTrack through the ``motioncapture`` package (optional extra).

``motioncapture`` (PyPI; the Python binding of libmotioncapture, the Crazyswarm project's C++ library)
ships binary wheels with the vendors' SDKs built in: ``vicon`` (Vicon DataStream), ``qualisys``
(Qualisys Track Manager's real-time protocol), ``vrpn`` (a VRPN server's trackers, direct, no ROS),
``optitrack`` (NatNet; the ``natnet`` source reads it with tracking flags and latency, prefer that) and
``mock`` (fixed poses at 100 Hz, for dry runs and tests). Install it with
``.venv/bin/pip install -e '.[mocap]'``.

The package's ``waitForNextFrame()`` blocks until the next frame, so a daemon thread waits for frames
and queues each tracked body's pose (the name is the rigid body's, or the VRPN tracker's); the
loop's ``read`` drains that queue through the shared checks. The package reports neither capture
times nor tracking flags: the receive time is the capture time (latency unknown, ``pose_latency``
empty), and a body the system has lost is simply absent, so its pose goes stale after ``max_age``.
Options beyond ``hostname`` go to the package as strings in ``options`` (``{"port": "22222"}`` for
Qualisys, ``{"interface_ip": "...", "port_command": "1510"}`` for OptiTrack, ``{"rigid_bodies":
"car(x,y,z,qw,qx,qy,qz);block(...)"}`` for mock).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Mapping

from hardware.confio import ConfigError, require
from hardware.mocap.source import COMMON_FIELDS, RawSample, RigidBodySource, common_options

SYSTEMS = ("vicon", "qualisys", "vrpn", "optitrack", "mock")
INSTALL = ".venv/bin/pip install -e '.[mocap]' (the motioncapture package)"


class MotionCaptureSource(RigidBodySource):
    """Poses from ``motioncapture.connect(system, {"hostname": hostname, **options})`` (see the
    module docstring). ``connect_timeout``: s to wait for the first frame before giving up."""

    kind = "motioncapture"

    def __init__(
        self,
        system: str = "vicon",
        hostname: str = "localhost",
        options: Mapping | None = None,
        connect_timeout: float = 10.0,
        **common,
    ):
        super().__init__(**common)
        require(system in SYSTEMS, "source.system", f"{system!r} is not one of {', '.join(SYSTEMS)}")
        require(isinstance(hostname, str) and hostname != "", "source.hostname", f"expected a host, got {hostname!r}")
        require(options is None or isinstance(options, Mapping), "source.options", "expected an object")
        for k, v in (options or {}).items():
            require(isinstance(v, (str, int, float)) and not isinstance(v, bool), f"source.options.{k}", "not a value")
        try:
            import motioncapture  # optional extra: the vendors' SDKs, built into the package's wheels
        except ImportError as e:
            raise ConfigError(f"source.kind: 'motioncapture' needs {INSTALL} ({e})") from None
        cfg = {"hostname": hostname, **{str(k): str(v) for k, v in (options or {}).items()}}
        self.system = system
        self._names = {body.name: role for role, body in self.bodies.items()}
        self._queue: deque = deque(maxlen=1024)  # (role, receive wall s, position, quat xyzw)
        self._stop = threading.Event()
        self._first = threading.Event()
        self._error: BaseException | None = None
        self.frames = 0
        self._mc = self._connect(motioncapture, system, cfg, connect_timeout)
        self._thread = threading.Thread(target=self._run, name="motioncapture", daemon=True)
        self._thread.start()
        if not self._first.wait(connect_timeout):
            self._stop.set()
            raise OSError(f"source: no frame from {system} at {hostname} within {connect_timeout:g} s")

    @staticmethod
    def _connect(module, system, cfg, timeout):
        box: dict = {}

        def connect():
            try:
                box["mc"] = module.connect(system, cfg)
            except Exception as e:  # noqa: BLE001  (the C++ library raises RuntimeError and others)
                box["error"] = e

        t = threading.Thread(target=connect, daemon=True)  # connect() blocks on an absent server
        t.start()
        t.join(timeout)
        if "mc" in box:
            return box["mc"]
        why = box.get("error", f"no answer within {timeout:g} s")
        raise OSError(f"source: motioncapture could not connect to {system} at {cfg['hostname']}: {why}")

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self._mc.waitForNextFrame()
                wall = time.time()
                self.frames += 1
                for name, rb in self._mc.rigidBodies.items():
                    role = self._names.get(name)
                    if role is None:
                        continue
                    p, q = rb.position, rb.rotation
                    self._queue.append((role, wall, (float(p[0]), float(p[1]), float(p[2])), (q.x, q.y, q.z, q.w)))
                self._first.set()
        except Exception as e:  # noqa: BLE001  (reported by read(); the poses go stale meanwhile)
            self._error = e

    def _poll(self) -> None:
        if self._error is not None:
            raise OSError(f"source: motioncapture stopped: {self._error}")
        while self._queue:
            role, wall, position, quat = self._queue.popleft()
            self.ingest(RawSample(role, None, wall, position, tuple(float(c) for c in quat)))

    def summary(self, mono: float | None = None) -> dict:
        return {**super().summary(mono), "system": self.system, "frames": self.frames}

    def close(self) -> None:
        self._stop.set()  # the thread ends after its current wait for a frame


FIELDS = ("system", "hostname", "options", "connect_timeout", *COMMON_FIELDS)


def build(spec: Mapping) -> MotionCaptureSource:
    """A :class:`MotionCaptureSource` from a ``source`` config mapping (``kind: motioncapture``)."""
    kw = {k: v for k, v in spec.items() if k in FIELDS and k not in COMMON_FIELDS}
    return MotionCaptureSource(**kw, **common_options(spec))
