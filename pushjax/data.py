"""On-disk pushing datasets: shards of trajectories plus a manifest, written atomically.

Layout of a dataset directory::

    manifest.json          schema_version, config, seed, package versions, split, shard list
    shard-00000.npz        trajectories [0, shard_size), concatenated along time

A shard holds, for its n trajectories with T_i controls each (all float32 unless noted):

    index      (n,) int64     trajectory index in the dataset
    policy     (n,) int32     0 straight, 1 curved, 2 random
    lost       (n,) int32     why the episode ended: 0 step limit, 1 no contact, 2 slid off, 3 behind
    length     (n,) int64     T_i, the number of control steps
    car_pose   (sum T_i+1, 3) car origin (x m, y m, theta rad) before each control and after the last
    block_pose (sum T_i+1, 3) block centre pose, same rows
    contact    (sum T_i+1,)   bool, bumper contact at that row
    control    (sum T_i, 2)   applied (speed m/s, steer rad), held for one control period dt
    physics_NAME (n,) float64 optional, one per parameter that ``data.randomize`` drew (NAME one of
                              ``pushjax.sim.physics.RANDOMIZED``): the trajectory's drawn value

Row j of trajectory i's poses is the state before its control j; row j+1 the state after it.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np

SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
POSE_FIELDS = ("car_pose", "block_pose", "contact")
TRAJ_FIELDS = ("index", "policy", "lost", "length")
PHYSICS_PREFIX = "physics_"  # optional columns of the drawn physics and timing, one value per trajectory


class DatasetError(ValueError):
    """A dataset directory that is missing, damaged, or of another schema or config."""


@dataclass
class Trajectory:
    """One episode at the control rate. ``T`` = number of controls."""

    index: int
    policy: int
    lost: int
    dt: float  # control period, s
    car_pose: np.ndarray  # (T+1, 3)
    block_pose: np.ndarray  # (T+1, 3)
    contact: np.ndarray  # (T+1,) bool
    control: np.ndarray  # (T, 2)
    physics: dict[str, float] | None = None  # drawn physics and timing (data.randomize); None: the scene's

    @property
    def block_rel(self) -> np.ndarray:
        """Block pose in the car frame (T+1, 3) (thesis p^{b->c})."""
        d = self.block_pose[:, :2] - self.car_pose[:, :2]
        c, s = np.cos(self.car_pose[:, 2]), np.sin(self.car_pose[:, 2])
        dth = (self.block_pose[:, 2] - self.car_pose[:, 2] + np.pi) % (2 * np.pi) - np.pi
        return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], dth], axis=-1)

    @property
    def path_length(self) -> float:
        """Distance travelled by the block, m."""
        return float(np.sum(np.linalg.norm(np.diff(self.block_pose[:, :2], axis=0), axis=-1)))


def package_versions() -> dict[str, str]:
    out = {}
    for name in ("pushjax", "jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


@functools.cache
def _umask() -> int:
    """The process' file-creation mask (read once: reading it means setting it)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: Path, payload: bytes) -> None:
    """Writes ``payload`` to ``path`` so that readers see the old file or the new one, never a part."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file the mode open() would
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def pack_shard(trajs: list[dict[str, np.ndarray]]) -> bytes:
    """Serialises trajectories (dicts of per-trajectory arrays) into npz bytes of the shard schema."""
    cols = {k: np.asarray([t[k] for t in trajs]) for k in TRAJ_FIELDS}
    cols["car_pose"] = np.concatenate([t["car_pose"] for t in trajs]).astype(np.float32)
    cols["block_pose"] = np.concatenate([t["block_pose"] for t in trajs]).astype(np.float32)
    cols["contact"] = np.concatenate([t["contact"] for t in trajs]).astype(bool)
    cols["control"] = np.concatenate([t["control"] for t in trajs]).astype(np.float32).reshape(-1, 2)
    names = [sorted(t.get("physics") or {}) for t in trajs]
    if any(n != names[0] for n in names):
        raise ValueError(f"the trajectories of one shard must draw the same parameters, got {names}")
    for name in names[0]:
        cols[PHYSICS_PREFIX + name] = np.asarray([t["physics"][name] for t in trajs], np.float64)
    buf = io.BytesIO()
    np.savez(buf, schema_version=np.int64(SCHEMA_VERSION), **cols)
    return buf.getvalue()


def unpack_shard(path: Path, dt: float) -> list[Trajectory]:
    """Reads one shard file into trajectories; raises DatasetError if damaged or of another schema."""
    try:
        with np.load(path) as z:
            cols = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001  (zipfile / pickle / OS errors all mean the same to a user)
        raise DatasetError(f"shard {path} cannot be read ({type(e).__name__}: {e})") from None
    version = int(cols.get("schema_version", -1))
    if version != SCHEMA_VERSION:
        raise DatasetError(f"shard {path} has schema_version {version}; this pushjax reads {SCHEMA_VERSION}")
    missing = [k for k in TRAJ_FIELDS + POSE_FIELDS + ("control",) if k not in cols]
    if missing:
        raise DatasetError(f"shard {path} lacks fields {missing}")
    rows = len(cols["car_pose"])
    want = {
        "car_pose": (rows, 3),
        "block_pose": (rows, 3),
        "contact": (rows,),
        "control": (len(cols["control"]), 2),
        **{k: (len(cols["index"]),) for k in TRAJ_FIELDS},
    }
    for name, shape in want.items():
        if cols[name].shape != shape:
            raise DatasetError(f"shard {path}: field {name} has shape {cols[name].shape}; expected {shape}")
    drawn = sorted(k for k in cols if k.startswith(PHYSICS_PREFIX))
    for name in drawn:
        if cols[name].shape != (len(cols["index"]),) or not np.issubdtype(cols[name].dtype, np.floating):
            raise DatasetError(
                f"shard {path}: field {name} has shape {cols[name].shape} ({cols[name].dtype}); "
                f"expected {(len(cols['index']),)} floats"
            )
    for name in ("car_pose", "block_pose", "control", *drawn):
        if not np.all(np.isfinite(cols[name])):
            raise DatasetError(f"shard {path}: field {name} holds NaN or inf")
    if np.any(cols["length"] < 0):
        raise DatasetError(f"shard {path}: negative trajectory lengths")
    out, p, c = [], 0, 0
    for i, n in enumerate(cols["length"].astype(int)):
        out.append(
            Trajectory(
                index=int(cols["index"][i]),
                policy=int(cols["policy"][i]),
                lost=int(cols["lost"][i]),
                dt=dt,
                car_pose=cols["car_pose"][p : p + n + 1],
                block_pose=cols["block_pose"][p : p + n + 1],
                contact=cols["contact"][p : p + n + 1],
                control=cols["control"][c : c + n],
                physics={k[len(PHYSICS_PREFIX) :]: float(cols[k][i]) for k in drawn} if drawn else None,
            )
        )
        p += n + 1
        c += n
    if p != len(cols["car_pose"]) or c != len(cols["control"]):
        raise DatasetError(f"shard {path} is inconsistent: lengths do not add up to its rows")
    return out


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_manifest(directory: Path) -> dict | None:
    """The manifest of ``directory``, ``None`` if it has none; DatasetError if it is unreadable."""
    path = Path(directory) / MANIFEST
    if not path.exists():
        return None
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path} is not valid JSON: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path} cannot be read: {e}") from None
    if not isinstance(manifest, dict):
        raise DatasetError(f"{path} must hold a JSON object, got {type(manifest).__name__}")
    version = manifest.get("schema_version")
    if version != SCHEMA_VERSION:
        raise DatasetError(
            f"{directory} holds a dataset of schema_version {version}; this pushjax "
            f"writes and reads {SCHEMA_VERSION}. Regenerate it with this pushjax (`pushjax "
            f"generate --out DIR`), or read it with the pushjax that wrote it."
        )
    check_manifest(path, manifest)
    return manifest


def _whole(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def check_manifest(path: Path, manifest: dict) -> None:
    """Raises DatasetError naming ``path`` unless the manifest's fields are well formed and
    consistent: a positive ``dt``; a split of distinct indices; shards with a plain file name in the
    directory, a hash, and disjoint index ranges; and, when ``complete``, ranges covering the split."""

    def bad(message: str):
        raise DatasetError(f"{path}: {message}")

    dt = manifest.get("dt")
    if not (isinstance(dt, (int, float)) and not isinstance(dt, bool) and np.isfinite(dt) and dt > 0):
        bad(f"dt={dt!r} must be a positive number of seconds")
    split = manifest.get("split")
    if not (isinstance(split, dict) and all(isinstance(split.get(k), list) for k in ("train", "test"))):
        bad("split must hold 'train' and 'test' lists of trajectory indices")
    indices = split["train"] + split["test"]
    if not all(_whole(i) and i >= 0 for i in indices) or len(set(indices)) != len(indices):
        bad("split indices must be distinct whole numbers >= 0, each in one split only")
    shards = manifest.get("shards")
    if not isinstance(shards, list):
        bad("shards must be a list")
    ranges = []
    for k, shard in enumerate(shards):
        if not isinstance(shard, dict):
            bad(f"shards[{k}] must be an object")
        name, first, count = shard.get("file"), shard.get("first"), shard.get("count")
        if not (isinstance(name, str) and name and Path(name).name == name and name not in (".", "..")):
            bad(f"shards[{k}].file={name!r} must be a file name inside the dataset directory")
        if not isinstance(shard.get("sha256"), str):
            bad(f"shards[{k}] lacks its sha256")
        if not (_whole(first) and _whole(count) and first >= 0 and count >= 1):
            bad(f"shards[{k}]: first={first!r} and count={count!r} must be whole numbers, count >= 1")
        ranges.append((first, first + count, name))
    ranges.sort()
    for (_lo, hi, a), (lo2, _, b) in zip(ranges, ranges[1:]):
        if lo2 < hi:
            bad(f"shards {a} and {b} overlap in trajectory indices (or one is listed twice)")
    if manifest.get("complete"):
        covered = {i for lo, hi, _ in ranges for i in range(lo, hi)}
        if covered != set(indices):
            bad(f"marked complete, but its shards hold {len(covered)} trajectories and its split names {len(indices)}")


def write_manifest(directory: Path, manifest: dict) -> None:
    atomic_write_bytes(Path(directory) / MANIFEST, json.dumps(manifest, indent=2).encode())


def split_indices(n: int, test_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, test) trajectory indices: a seeded shuffle, the last ``test_fraction`` held out."""
    perm = np.random.default_rng((seed, 0x5EED)).permutation(n)
    n_test = int(round(test_fraction * n))
    return np.sort(perm[: n - n_test]), np.sort(perm[n - n_test :])


@dataclass
class Dataset:
    """A loaded dataset: trajectories by split, with the manifest they came from."""

    manifest: dict
    trajectories: list[Trajectory]

    @property
    def dt(self) -> float:
        return float(self.manifest["dt"])

    def split(self, name: str) -> list[Trajectory]:
        """``train`` or ``test`` trajectories (80/20 by trajectory by default)."""
        if name not in ("train", "test"):
            raise ValueError(f"split must be 'train' or 'test', got {name!r}")
        keep = set(self.manifest["split"][name])
        return [t for t in self.trajectories if t.index in keep]


def load(directory: str | Path, verify: bool = True) -> Dataset:
    """Loads every shard of a complete or partial dataset; checks hashes when ``verify``."""
    directory = Path(directory)
    if not directory.is_dir():
        raise DatasetError(f"dataset directory {directory} does not exist")
    manifest = read_manifest(directory)
    if manifest is None:
        raise DatasetError(f"{directory} has no {MANIFEST}: not a pushjax dataset")
    trajs: list[Trajectory] = []
    for shard in manifest["shards"]:
        path = directory / shard["file"]
        if not path.is_file():
            raise DatasetError(f"shard {path} is missing or not a file")
        if verify and sha256(path) != shard["sha256"]:
            raise DatasetError(f"shard {path} does not match its hash in the manifest")
        got = unpack_shard(path, float(manifest["dt"]))
        want = list(range(shard["first"], shard["first"] + shard["count"]))
        if [t.index for t in got] != want:
            raise DatasetError(
                f"shard {path} holds trajectories {[t.index for t in got][:5]}...; its manifest "
                f"entry says {shard['count']} from index {shard['first']}"
            )
        trajs += got
    trajs.sort(key=lambda t: t.index)
    return Dataset(manifest=manifest, trajectories=trajs)


def iter_windows(trajs: list[Trajectory]) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(block_rel (T+1, 3), control (T, 2)) per trajectory: what the dynamics models learn from."""
    for t in trajs:
        yield t.block_rel, t.control
