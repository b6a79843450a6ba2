"""Reading and writing SBPL ``.mprim`` motion-primitive files.

Layout (one ``key: value`` per line, then pose lines)::

    resolution_m: 0.050000
    numberofangles: 16
    totalnumberofprimitives: 80
    primID: 0
    startangle_c: 0
    endpose_c: 20 0 0                 # dx dy (cells), end heading bin
    additionalactioncostmult: 1
    intermediateposes: 41
    0.000000 0.000000 0.000000        # x m, y m from the start cell centre; absolute theta rad
    ...

The end heading bin may be written unnormalised (e.g. 16 or -1); it is read modulo the bin count.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from pushjax.planning.primitives import Primitive, PrimitiveSet


class MprimError(ValueError):
    """A malformed ``.mprim`` file; the message names the file, line and field."""


def write(path, prims: PrimitiveSet) -> Path:
    """Writes ``prims`` to ``path`` in the SBPL layout; returns the path."""
    lines = [
        f"resolution_m: {prims.resolution:.6f}",
        f"numberofangles: {prims.num_headings}",
        f"totalnumberofprimitives: {len(prims.primitives)}",
    ]
    by_angle = sorted(range(len(prims.primitives)), key=lambda i: prims.primitives[i].start_angle)
    prim_id = {}
    for i in by_angle:
        a = prims.primitives[i].start_angle
        prim_id[i] = sum(1 for j in prim_id if prims.primitives[j].start_angle == a)
    for i in by_angle:
        p = prims.primitives[i]
        lines += [
            f"primID: {prim_id[i]}",
            f"startangle_c: {p.start_angle}",
            f"endpose_c: {p.dx} {p.dy} {p.end_angle}",
            f"additionalactioncostmult: {p.cost_mult}",
            f"intermediateposes: {len(p.poses)}",
        ]
        lines += [f"{x:.6f} {y:.6f} {t:.6f}" for x, y, t in p.poses]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


class _Lines:
    def __init__(self, path: Path):
        self.path = path
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            raise MprimError(f"{path}: not a text .mprim file") from None
        self.lines = [(i + 1, ln.strip()) for i, ln in enumerate(text.splitlines()) if ln.strip()]
        self.pos = 0

    def error(self, msg, lineno=None):
        where = f"{self.path}:{lineno}" if lineno else str(self.path)
        return MprimError(f"{where}: {msg}")

    def next(self, what):
        if self.pos >= len(self.lines):
            raise self.error(f"file ends where '{what}' was expected")
        item = self.lines[self.pos]
        self.pos += 1
        return item

    def field(self, key, count, kind=int):
        lineno, text = self.next(key)
        name, sep, rest = text.partition(":")
        if not sep or name.strip() != key:
            raise self.error(f"expected '{key}: ...', found '{text}'", lineno)
        parts = rest.split()
        if len(parts) != count:
            raise self.error(f"'{key}' needs {count} value(s), found '{rest.strip()}'", lineno)
        try:
            values = [kind(v) for v in parts]
        except ValueError:
            raise self.error(f"'{key}' must hold {kind.__name__} values, found '{rest.strip()}'", lineno) from None
        return (values[0] if count == 1 else values), lineno


def read(path) -> PrimitiveSet:
    """Reads an SBPL ``.mprim`` file; raises :class:`MprimError` naming the line on malformed input."""
    path = Path(path)
    if path.is_dir():
        raise MprimError(f"{path} is a directory, not a motion primitive file")
    if not path.is_file():
        raise FileNotFoundError(f"motion primitive file {path} does not exist")
    src = _Lines(path)
    res, ln = src.field("resolution_m", 1, float)
    if not (math.isfinite(res) and res > 0):
        raise src.error(f"resolution_m={res} must be > 0", ln)
    n, ln = src.field("numberofangles", 1)
    if n < 1:
        raise src.error(f"numberofangles={n} must be >= 1", ln)
    total, ln = src.field("totalnumberofprimitives", 1)
    if total < 1:
        raise src.error(f"totalnumberofprimitives={total} must be >= 1", ln)
    prims = []
    for _ in range(total):
        src.field("primID", 1)
        start, ln = src.field("startangle_c", 1)
        if not 0 <= start < n:
            raise src.error(f"startangle_c={start} must be in [0, {n - 1}]", ln)
        (dx, dy, end), ln_end = src.field("endpose_c", 3)
        mult, ln = src.field("additionalactioncostmult", 1)
        if mult < 1:
            raise src.error(f"additionalactioncostmult={mult} must be >= 1", ln)
        count, ln = src.field("intermediateposes", 1)
        if count < 2:
            raise src.error(f"intermediateposes={count} must be >= 2 (start and end)", ln)
        poses = []
        for _k in range(count):
            lineno, text = src.next("an intermediate pose 'x y theta'")
            parts = text.split()
            try:
                vals = [float(v) for v in parts]
            except ValueError:
                vals = []
            if len(vals) != 3 or not all(map(math.isfinite, vals)):
                raise src.error(f"expected an intermediate pose 'x y theta' (3 numbers), found '{text}'", lineno)
            poses.append(vals)
        poses = np.asarray(poses)
        tol = 0.5 * res + 1e-6
        if np.hypot(*poses[0, :2]) > tol or np.hypot(poses[-1, 0] - dx * res, poses[-1, 1] - dy * res) > tol:
            raise src.error(
                f"intermediate poses run from ({poses[0, 0]:.4f}, {poses[0, 1]:.4f}) to "
                f"({poses[-1, 0]:.4f}, {poses[-1, 1]:.4f}) m, but endpose_c is ({dx}, {dy}) cells "
                f"of {res} m from the start cell",
                ln_end,
            )
        step = 2 * math.pi / n
        for pose, bin_, which in ((poses[0], start, "first"), (poses[-1], end, "last")):
            # the search bins swept cells by pose heading: a pose off its bin would be checked wrongly
            off = (pose[2] - bin_ * step + math.pi) % (2 * math.pi) - math.pi
            if abs(off) > 0.5 * step + 1e-6:
                raise src.error(
                    f"the {which} intermediate pose has theta={pose[2]:.4f} rad, outside heading bin "
                    f"{bin_ % n} of {n} ({bin_ % n * step:.4f} rad)",
                    ln_end,
                )
        prims.append(Primitive(start, dx, dy, end % n, mult, poses))
    if src.pos < len(src.lines):
        lineno, text = src.lines[src.pos]
        raise src.error(f"unexpected content after {total} primitives: '{text}'", lineno)
    return PrimitiveSet(res, n, tuple(prims))
