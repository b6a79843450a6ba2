"""Batched, resumable dataset generation with the thesis' policies, sharded over local devices.

One dataset shard is one batch of episodes simulated in lockstep (finished episodes freeze). The
batch axis is split over every local device with ``jax.sharding`` (a 1-D mesh named ``batch``), so
the same code runs on one CPU, one GPU or many; a trajectory's controls depend only on the seed and
its index (its poses too, up to float32 rounding that depends on the batch: see :mod:`policies`).

Several hosts (``jax.distributed``) share one output directory on a shared file system: process
``i`` of ``n`` simulates the shards ``k`` with ``k % n == i`` on its own devices and records each in
a sidecar ``shard-k.json``; after a barrier, process 0 writes the complete manifest. The data equal
a one-process run's with the same shard size, since each shard depends only on the seed and its indices.
"""

from __future__ import annotations

import hashlib
import json
import re
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm.auto import tqdm

from pushjax import config as config_lib
from pushjax import data as data_lib
from pushjax.sim.env import LOST_REASONS, PushEnv
from pushjax.sim.physics import ACTUATION, PHYSICS, PhysicsBatch, with_leaves
from pushjax.sim.policies import POLICIES, DataConfig, EpisodeSpec, episode_specs


def batch_mesh(devices=None) -> Mesh:
    """A 1-D mesh over ``devices`` (default: all local devices) with axis name ``batch``."""
    devices = jax.local_devices() if devices is None else devices
    return Mesh(np.asarray(devices), ("batch",))


def _pad(x: np.ndarray, n: int) -> np.ndarray:
    """Pads axis 0 to length ``n`` by repeating the last row (padding rows are dropped later)."""
    if len(x) == n:
        return x
    return np.concatenate([x, np.repeat(x[-1:], n - len(x), axis=0)])


class BatchRunner:
    """Runs batches of episodes in the MJX environment; compiled once per (env, batch size).
    ``cached_runner`` keeps one per settings for the process."""

    def __init__(self, env: PushEnv, redraw_every: int, chunk_steps: int, mesh: Mesh | None = None):
        self.env, self.redraw_every, self.chunk_steps = env, redraw_every, chunk_steps
        self.mesh = mesh if mesh is not None else batch_mesh()
        self._shard = NamedSharding(self.mesh, PartitionSpec("batch"))
        self._replicated = NamedSharding(self.mesh, PartitionSpec())
        self._chunk = jax.jit(self._chunk_fn)
        self._chunk_varied = jax.jit(self._chunk_varied_fn, static_argnums=(4,))
        self._reset = jax.jit(jax.vmap(env._reset, in_axes=(None, 0, 0, 0)))
        self._physics = None  # the PhysicsBatch of randomized runs, built at the first

    @property
    def physics(self) -> PhysicsBatch:
        """Per-row MJX model leaves of randomized physics (one MuJoCo compile per distinct row, cached)."""
        if self._physics is None:
            self._physics = PhysicsBatch(self.env)
        return self._physics

    def _chunk_fn(self, model, state, segments):
        return self._scan(jax.vmap(self.env._step, in_axes=(None, 0, 0)), model, state, segments)

    def _chunk_varied_fn(self, model, varied, state, segments, idx):
        """:meth:`_chunk_fn` with the model leaves ``idx`` given per row in ``varied`` (B, ...)."""
        step = jax.vmap(lambda leaves, s, a: self.env._step(with_leaves(model, idx, leaves), s, a))
        return self._scan(lambda _, s, a: step(varied, s, a), model, state, segments)

    def _scan(self, step, model, state, segments):
        rows = jnp.arange(segments.shape[0])

        def body(s, _):
            seg = jnp.minimum(s.steps // self.redraw_every, segments.shape[1] - 1)
            s = step(model, s, segments[rows, seg])
            return s, (s.obs.car, s.obs.block, s.obs.contact, s.action, s.done, s.lost)

        return jax.lax.scan(body, state, None, length=self.chunk_steps)

    def run(self, spec: EpisodeSpec, progress: Callable[[int], None] | None = None, batch: int = 0) -> list[dict]:
        """Simulates every episode of ``spec`` until it is done; returns per-trajectory dicts.

        The batch is padded (with copies of the last episode) to at least ``batch`` rows and to a
        multiple of the device count, so a dataset's short last shard reuses the full shards' program.
        """
        n = len(spec.index)
        n_dev = self.mesh.devices.size
        b = -(-max(n, batch) // n_dev) * n_dev
        put = lambda x: jax.device_put(jnp.asarray(_pad(np.asarray(x), b), jnp.float32), self._shard)
        model = jax.device_put(self.env.mjx_model, self._replicated)
        state = self._reset(model, put(spec.heading), put(spec.offset), put(spec.yaw_offset))
        segments = put(spec.segments)
        drawn = spec.physics or {}
        chunk = self._chunk
        if any(name in drawn for name in PHYSICS):  # each row simulates its own MJX model leaves
            defaults = zip(PHYSICS, self.physics.defaults)
            values = np.stack([drawn.get(name, np.full(n, d)) for name, d in defaults], axis=1)
            idx, varied = self.physics.batch(values)
            varied = jax.device_put(tuple(jnp.asarray(_pad(x, b)) for x in varied), self._shard)
            chunk = lambda model, state, segments: self._chunk_varied(model, varied, state, segments, idx)
        if any(name in drawn for name in ACTUATION):  # each row its own actuators
            state = state.replace(actuator=jax.device_put(self._actuators(drawn, n, b), self._shard))
        first = (np.asarray(state.obs.car), np.asarray(state.obs.block), np.asarray(state.obs.contact))
        chunks = []
        limit = -(-self.env.sim.max_steps // self.env.substeps)
        taken = 0
        while taken < limit:
            state, rec = chunk(model, state, segments)
            rec = jax.tree_util.tree_map(np.asarray, rec)
            chunks.append(rec)
            if progress is not None:  # the last chunk may run past the limit: count only up to it
                progress(min(self.chunk_steps, limit - taken))
            taken += self.chunk_steps
            if rec[4][-1, :n].all():
                break
        car, block, contact, action, done, lost = (np.concatenate(parts, axis=0) for parts in zip(*chunks))
        out = []
        for i in range(n):
            ended = np.flatnonzero(done[:, i])
            t_len = int(ended[0]) + 1 if len(ended) else len(done)
            out.append(
                {
                    "index": int(spec.index[i]),
                    "policy": int(spec.policy[i]),
                    "lost": int(lost[t_len - 1, i]),
                    "length": t_len,
                    "car_pose": np.concatenate([first[0][i : i + 1], car[:t_len, i]]),
                    "block_pose": np.concatenate([first[1][i : i + 1], block[:t_len, i]]),
                    "contact": np.concatenate([first[2][i : i + 1], contact[:t_len, i]]),
                    "control": action[:t_len, i],
                    **({"physics": {k: float(v[i]) for k, v in drawn.items()}} if drawn else {}),
                }
            )
        return out

    def _actuators(self, drawn: dict, n: int, b: int):
        """Per-row :class:`~pushjax.sim.env.Actuator` (b rows, padded): the drawn timing, else ``sim``'s."""
        env, sim = self.env, self.env.sim
        delays = drawn.get("command_delay", np.full(n, sim.command_delay))
        steps = np.array([env.whole_steps(float(d), "command_delay") for d in delays], np.int32)
        rate = drawn.get("steer_rate", np.full(n, np.inf if sim.steer_rate is None else sim.steer_rate))
        tau = drawn.get("speed_time_constant", np.full(n, sim.speed_time_constant))
        cols = (_pad(steps, b), _pad(np.asarray(rate, np.float32), b), _pad(np.asarray(tau, np.float32), b))
        return jax.vmap(env.actuator)(*(jnp.asarray(x) for x in cols))


# Settings that only pace the work, not the data: a resume may change them.
_PACING = ("chunk_steps",)


def _config_record(settings) -> dict:
    """The parts of the settings that define a dataset (a resume must match them)."""
    return {
        "scene": config_lib.to_dict(settings.scene),
        "sim": config_lib.to_dict(settings.sim),
        "data": config_lib.to_dict(settings.data),
    }


def _defining(record) -> dict:
    """``record`` without the pacing settings (what a resume and a shard's hash compare), and without
    ``data.randomize`` where it draws nothing: such data equal those of a pushjax before domain
    randomization, whose datasets therefore keep their hash and resume."""
    if not isinstance(record, dict) or not isinstance(record.get("data"), dict):
        return record
    unset = lambda k, v: k == "randomize" and isinstance(v, dict) and all(x is None for x in v.values())
    return {**record, "data": {k: v for k, v in record["data"].items() if k not in _PACING and not unset(k, v)}}


def config_hash(settings) -> str:
    """sha256 of the dataset-defining settings: every shard record carries it, so a shard that
    another run left in the directory is never taken for one of this run."""
    text = json.dumps(_defining(_config_record(settings)), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def prepare_output(out: Path, settings) -> dict:
    """The manifest to continue from in ``out``: a fresh one, or the one a killed run left.

    Refuses (DatasetError, nothing touched) a directory that holds other files, another schema
    or a dataset made with another config.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise data_lib.DatasetError(f"--out {out} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    manifest = data_lib.read_manifest(out)
    record = _config_record(settings)
    if manifest is None:
        # Shards and sidecars of other processes of the same run may already be there.
        others = [p.name for p in out.iterdir() if not p.name.startswith(".") and not _SHARD_FILE.match(p.name)]
        if others:
            raise data_lib.DatasetError(
                f"--out {out} holds files that are not a pushjax dataset "
                f"({', '.join(sorted(others)[:3])}...); use an empty or new directory"
            )
        train, test = data_lib.split_indices(
            settings.data.trajectories, settings.data.test_fraction, settings.data.seed
        )
        return {
            "schema_version": data_lib.SCHEMA_VERSION,
            "complete": False,
            "seed": settings.data.seed,
            "dt": settings.sim.control_dt,
            "physics_dt": settings.scene.physics.timestep,
            "config": record,
            "packages": data_lib.package_versions(),
            "split": {"train": train.tolist(), "test": test.tolist()},
            "shards": [],
        }
    diffs = list(config_lib.differences(_defining(manifest.get("config")), _defining(record)))
    if diffs:
        raise data_lib.DatasetError(
            f"--out {out} holds a dataset made with another config: "
            + "; ".join(diffs[:5])
            + ". Use another directory."
        )
    versions = list(config_lib.differences(manifest.get("packages"), data_lib.package_versions()))
    if versions:
        warnings.warn(
            f"--out {out} was started with other package versions: {'; '.join(versions)}. "
            "The shards written now record the versions that wrote them.",
            stacklevel=2,
        )
    manifest["config"] = record  # the pacing settings of this run
    return manifest


_SHARD_FILE = re.compile(r"^shard-\d{5}\.(npz|json)$")


def _remove_stale_temps(out: Path, index: int, count: int) -> None:
    """Deletes the partial files a killed run left (``.NAME.*.tmp``) that this process would write:
    those of its own shards (``k % count == index``), and, for process 0, every other one (the
    manifest's). Another process' temp file may be a write in flight, so it is left alone."""
    for stale in out.glob(".*.tmp"):
        shard = re.match(r"\.shard-(\d+)\.", stale.name)
        if (int(shard.group(1)) % count == index) if shard else index == 0:
            stale.unlink(missing_ok=True)


def _sidecar(out: Path, k: int) -> Path:
    return out / f"shard-{k:05d}.json"


def _finished_shards(out: Path, manifest: dict, settings, digest: str) -> dict[int, dict]:
    """Records of this run's shards whose file is present and intact, from the manifest and from
    sidecars. A record counts only with this run's layout (``first``, ``count`` of shard ``k``) and,
    for a sidecar, this run's config hash ``digest``; a sidecar of another config is refused (DatasetError)."""
    cfg = settings.data

    def laid_out(rec) -> bool:
        k = rec["shard"]
        return rec.get("first") == k * cfg.shard_size and rec.get("count") == min(
            cfg.shard_size, cfg.trajectories - k * cfg.shard_size
        )

    records = {}
    for k, rec in enumerate(manifest["shards"]):
        if not _is_shard_record(rec):
            raise data_lib.DatasetError(
                f"--out {out}: manifest shards[{k}] is not a shard record of "
                "`pushjax generate` (shard, file, sha256); use another directory"
            )
        records[rec["shard"]] = rec  # the manifest's config was checked against this run's
    for side in out.glob("shard-*.json"):
        try:
            rec = json.loads(side.read_text())
        except (json.JSONDecodeError, OSError, UnicodeDecodeError):
            continue  # a sidecar being written right now; its shard is redone or picked up later
        if not _is_shard_record(rec):
            continue  # not ours: its shard is simply made again
        if rec.get("config_sha256") != digest:
            raise data_lib.DatasetError(
                f"--out {out}: {side.name} records a shard of another dataset (other settings or seed, "
                "or an older pushjax); use another directory, or delete that run's shard files"
            )
        records.setdefault(rec["shard"], rec)
    return {
        k: r
        for k, r in records.items()
        if laid_out(r) and (out / r["file"]).exists() and data_lib.sha256(out / r["file"]) == r["sha256"]
    }


def _is_shard_record(rec) -> bool:
    return (
        isinstance(rec, dict)
        and isinstance(rec.get("shard"), int)
        and not isinstance(rec["shard"], bool)
        and isinstance(rec.get("file"), str)
        and _SHARD_FILE.match(rec["file"]) is not None
        and isinstance(rec.get("sha256"), str)
    )


def _global_barrier(name: str) -> None:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils  # multi-process runs only

        multihost_utils.sync_global_devices(name)


_RUNNERS: dict = {}  # (scene, sim, redraw_every, chunk_steps, device ids) -> BatchRunner
_MAX_RUNNERS = 4


def cached_runner(scene, sim, redraw_every: int, chunk_steps: int, mesh: Mesh | None = None) -> BatchRunner:
    """The BatchRunner of these settings, built once per process: later ``generate`` calls with equal
    settings (a resumed run, the next dataset of a sweep) reuse its traced programs instead of
    tracing MJX again (seconds per call on a CPU)."""
    mesh = mesh if mesh is not None else batch_mesh()
    key = (scene, sim, redraw_every, chunk_steps, tuple(d.id for d in mesh.devices.flat), mesh.axis_names)
    if key not in _RUNNERS:
        if len(_RUNNERS) >= _MAX_RUNNERS:
            _RUNNERS.pop(next(iter(_RUNNERS)))  # the oldest
        _RUNNERS[key] = BatchRunner(PushEnv(scene, sim), redraw_every, chunk_steps, mesh)
    return _RUNNERS[key]


def generate(
    out: str | Path,
    settings,
    progress: bool = True,
    mesh: Mesh | None = None,
    process_index: int | None = None,
    process_count: int | None = None,
    barrier: Callable[[str], None] | None = None,
) -> dict:
    """Writes (or resumes) a dataset in ``out``; returns a summary dict.

    Shards are written atomically and the manifest is updated after each one, so a killed run
    leaves only whole shards and the next run continues from the first missing one.

    ``process_index`` / ``process_count`` (default: ``jax.process_index()`` / ``jax.process_count()``,
    which ``jax.distributed.initialize`` sets) split the shards over processes; ``barrier(name)``
    waits for all of them (default: a ``jax.distributed`` barrier when there are several).
    """
    out = Path(out)
    cfg: DataConfig = settings.data
    index = jax.process_index() if process_index is None else int(process_index)
    count = jax.process_count() if process_count is None else int(process_count)
    if not 0 <= index < count:
        raise ValueError(f"process_index={index} must lie in [0, process_count={count})")
    barrier = _global_barrier if barrier is None else barrier
    if settings.sim.gap / cfg.speed_min > settings.sim.approach_timeout:
        warnings.warn(
            f"at data.speed_min={cfg.speed_min} m/s the car needs {settings.sim.gap / cfg.speed_min:.1f} s "
            f"to close sim.gap={settings.sim.gap} m, longer than sim.approach_timeout="
            f"{settings.sim.approach_timeout} s: the slowest episodes end before they touch the block",
            stacklevel=2,
        )
    manifest = prepare_output(out, settings)
    _remove_stale_temps(out, index, count)
    digest, versions = config_hash(settings), data_lib.package_versions()
    done = _finished_shards(out, manifest, settings, digest)
    n_shards = -(-cfg.trajectories // cfg.shard_size)
    todo = [k for k in range(n_shards) if k not in done and k % count == index]
    runner = cached_runner(settings.scene, settings.sim, cfg.redraw_every, cfg.chunk_steps, mesh)
    env = runner.env
    limit = -(-settings.sim.max_steps // env.substeps)
    t0 = time.perf_counter()
    physics_steps = 0
    bar = tqdm(
        total=len(todo) * limit,
        unit="step",
        desc="generate",
        disable=not progress,
        bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} control steps [{elapsed}<{remaining}]",
    )

    def publish():
        manifest["shards"] = [done[i] for i in sorted(done)]
        manifest["complete"] = len(done) == n_shards
        data_lib.write_manifest(out, manifest)

    for k in todo:
        lo, hi = k * cfg.shard_size, min((k + 1) * cfg.shard_size, cfg.trajectories)
        spec = episode_specs(cfg, np.arange(lo, hi), settings.sim.max_steps, settings.scene.physics.timestep)
        before = bar.n
        trajs = runner.run(spec, progress=bar.update, batch=min(cfg.shard_size, cfg.trajectories))
        bar.update(limit - (bar.n - before))
        physics_steps += sum(t["length"] for t in trajs) * env.substeps
        name = f"shard-{k:05d}.npz"
        data_lib.atomic_write_bytes(out / name, data_lib.pack_shard(trajs))
        done[k] = {
            "shard": k,
            "file": name,
            "first": lo,
            "count": hi - lo,
            "sha256": data_lib.sha256(out / name),
            "steps": int(sum(t["length"] for t in trajs)),
            "config_sha256": digest,
            "packages": versions,
        }
        if count > 1:
            data_lib.atomic_write_bytes(_sidecar(out, k), json.dumps(done[k]).encode())
        if index == 0:
            publish()
    bar.close()
    wall = time.perf_counter() - t0
    if count > 1:
        barrier("pushjax-generate")
        done = _finished_shards(out, manifest, settings, digest)
    if index == 0:
        publish()
        if manifest["complete"]:
            for k in range(n_shards):  # the manifest now holds every record
                _sidecar(out, k).unlink(missing_ok=True)
    if count > 1:
        barrier("pushjax-generate-manifest")
    if index != 0 and data_lib.read_manifest(out) is None:
        # Only without a real barrier (process 0 has not run yet): report this process's part.
        return {
            "out": str(out),
            "process_index": index,
            "complete": False,
            "shards_written": len(todo),
            "wall_s": round(wall, 3),
            "devices": [str(d) for d in jax.local_devices()],
        }
    return summarize(out, shards_written=len(todo), wall_s=wall, physics_steps=physics_steps)


def summarize(out: Path, shards_written: int = 0, wall_s: float = 0.0, physics_steps: int = 0) -> dict:
    """Counts, lengths and end reasons of the dataset in ``out``."""
    ds = data_lib.load(out)
    lengths = np.array([t.path_length for t in ds.trajectories]) if ds.trajectories else np.zeros(1)
    steps = sum(len(t.control) for t in ds.trajectories)
    return {
        "out": str(out),
        "complete": bool(ds.manifest["complete"]),
        "trajectories": len(ds.trajectories),
        "control_steps": int(steps),
        "train": len(ds.manifest["split"]["train"]),
        "test": len(ds.manifest["split"]["test"]),
        "shards": len(ds.manifest["shards"]),
        "shards_written": shards_written,
        "block_path_m": {"min": float(lengths.min()), "mean": float(lengths.mean()), "max": float(lengths.max())},
        "policies": {p: sum(t.policy == i for t in ds.trajectories) for i, p in enumerate(POLICIES)},
        "ended_by": {
            LOST_REASONS[k] if k else "step limit": sum(t.lost == k for t in ds.trajectories) for k in LOST_REASONS
        },
        "wall_s": round(wall_s, 3),
        "physics_steps_per_s": round(physics_steps / wall_s, 1) if wall_s > 0 else None,
        "devices": [str(d) for d in jax.local_devices()],
    }
