"""The controller driving the MJX simulator at the control rate, one or many loops at once.

Each control period: build the model's :class:`~pushjax.models.base.History` from ring buffers,
call the MPC (one jitted step), apply the command in the simulator for ``sim.control_dt`` s, record.
A loop ends at the goal (block within ``goal_tolerance`` of the path's end), when the simulator
reports lost contact, or at the time limit. Loops run in jitted chunks of ``chunk`` periods; a batch
of loops (different start offsets or headings) is one ``vmap`` of the same program.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from pushjax import metrics
from pushjax.config import Validated, param
from pushjax.models.base import History
from pushjax.mpc import MPC, MPCState
from pushjax.paths import Reference
from pushjax.sim.env import LOST_REASONS, PushEnv, State

CONTROLLERS = ("lstm", "gp", "transformer", "stable", "mjx")


@dataclasses.dataclass(frozen=True)
class RunConfig(Validated):
    """One closed-loop experiment."""

    controller: str = param("stable", choices=CONTROLLERS)
    path: str = param("semicircle:5", doc="straight:L | semicircle:R | s-turn:R | left-turn:R | file:PATH.json")
    offset: float = param(0.0, lo=-0.2, hi=0.2, doc="initial lateral displacement of the block, m")
    goal_tolerance: float = param(0.03, lo=0.0, lo_open=True, doc="m")
    max_time: Optional[float] = param(None, lo=0.0, lo_open=True,
                                      doc="s; None: twice the path length at the MPC speed plus 5 s")
    chunk: int = param(50, lo=1, doc="control periods per device call")
    model_dir: Optional[str] = param(None, doc="checkpoint of a learned model (default: the shipped one)")


class LoopState(struct.PyTreeNode):
    env: State
    mpc: MPCState
    rel: jax.Array      # (N, 3) history of block poses relative to the car
    ctl: jax.Array      # (N, 2) controls after each of them (last row unused)
    length: jax.Array   # () valid history rows
    done: jax.Array     # ()
    success: jax.Array  # ()
    steps: jax.Array    # () control periods taken


class Record(struct.PyTreeNode):
    car: jax.Array
    block: jax.Array
    slide: jax.Array
    contact: jax.Array
    command: jax.Array
    best_cost: jax.Array
    stopped: jax.Array
    done: jax.Array


class ClosedLoop:
    """Runs ``mpc`` on ``env`` along references. ``mpc_params`` default to ``mpc.params``."""

    def __init__(self, env: PushEnv, mpc: MPC, goal_tolerance: float = 0.03, chunk: int = 50):
        self.env, self.mpc = env, mpc
        self.tol, self.chunk = goal_tolerance, chunk
        self.n_hist = max(1, mpc.model.history_size)
        self.uses_sim = getattr(mpc.model, "name", "") == "mjx"
        self._chunk = jax.jit(self._chunk_impl)
        self._chunk_batch = jax.jit(jax.vmap(self._chunk_impl, in_axes=(None, None, 0, None)))

    def init(self, env_state: State, key=None) -> LoopState:
        n = self.n_hist
        rel = jnp.zeros((n, 3), jnp.float32).at[-1].set(env_state.obs.block_rel)
        return LoopState(env=env_state, mpc=self.mpc.init(key), rel=rel, ctl=jnp.zeros((n, 2), jnp.float32),
                         length=jnp.ones((), jnp.int32), done=jnp.zeros((), bool),
                         success=jnp.zeros((), bool), steps=jnp.zeros((), jnp.int32))

    def _period(self, env_model, mpc_params, s: LoopState, reference: Reference):
        history = History(block_rel=s.rel, control=s.ctl, length=s.length, car=s.env.obs.car,
                          sim_state=s.env if self.uses_sim else None)
        command, mpc_state, info = self.mpc._step_impl(mpc_params, s.mpc, history, reference)
        # The loop's own time limit governs, not the simulator's episode step limit.
        env_state = self.env._step(env_model, s.env.replace(done=jnp.zeros((), bool)), command)
        ctl = jnp.roll(s.ctl.at[-1].set(command), -1, axis=0).at[-1].set(0.0)
        rel = jnp.roll(s.rel, -1, axis=0).at[-1].set(env_state.obs.block_rel)
        at_goal = jnp.linalg.norm(env_state.obs.block[:2] - reference.goal[:2]) <= self.tol
        lost = env_state.lost != 0
        new = LoopState(env=env_state, mpc=mpc_state, rel=rel, ctl=ctl,
                        length=jnp.minimum(s.length + 1, self.n_hist), done=at_goal | lost,
                        success=at_goal & ~lost, steps=s.steps + 1)
        new = jax.tree_util.tree_map(lambda old, nw: jnp.where(s.done, old, nw), s, new)
        rec = Record(car=new.env.obs.car, block=new.env.obs.block, slide=new.env.obs.slide,
                     contact=new.env.obs.contact, command=command, best_cost=info.best_cost,
                     stopped=info.stopped, done=new.done)
        return new, rec

    def _chunk_impl(self, env_model, mpc_params, s: LoopState, reference: Reference):
        return jax.lax.scan(lambda c, _: self._period(env_model, mpc_params, c, reference), s, None,
                            length=self.chunk)

    def run(self, reference: Reference, offset: float = 0.0, heading: float = 0.0, max_time: float = 60.0,
            mpc_params=None, batch_offsets: Optional[np.ndarray] = None, progress=None) -> list[dict]:
        """Runs one loop (or one per entry of ``batch_offsets``) and returns per-loop logs (numpy)."""
        params = self.mpc.params if mpc_params is None else mpc_params
        if batch_offsets is None:
            state = self.init(self.env.reset(heading, offset))
            run_chunk = lambda s: self._chunk(self.env.mjx_model, params, s, reference)
        else:
            b = len(batch_offsets)
            envs = self.env.reset_batch(np.full(b, heading), np.asarray(batch_offsets), np.zeros(b))
            # Every loop samples with the MPC's own seed, so a batched loop equals the single one.
            keys = jnp.tile(jax.random.PRNGKey(self.mpc.config.seed)[None], (b, 1))
            state = jax.vmap(self.init)(envs, keys)
            # vmap puts the loop axis first; records are (time, loop, ...) like the single case.
            run_chunk = lambda s: _time_major(self._chunk_batch(self.env.mjx_model, params, s, reference))
        limit = int(np.ceil(max_time / self.env.sim.control_dt))
        records, taken = [], 0
        while taken < limit:
            state, rec = run_chunk(state)
            rec = jax.tree_util.tree_map(np.asarray, rec)
            records.append(rec)
            taken += self.chunk
            if progress is not None:
                progress(self.chunk)
            if np.all(rec.done[-1]):
                break
        rec = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=0), *records)
        final = jax.tree_util.tree_map(np.asarray, state)
        return _split_logs(rec, final, batch_offsets is not None)


def _time_major(out):
    state, rec = out
    return state, jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), rec)


def _split_logs(rec: Record, final: LoopState, batched: bool) -> list[dict]:
    logs = []
    count = rec.car.shape[1] if batched else 1
    for i in range(count):
        pick = (lambda x: x[:, i]) if batched else (lambda x: x)
        done = pick(rec.done)
        end = int(np.argmax(done)) + 1 if done.any() else len(done)
        lost = int(final.env.lost[i] if batched else final.env.lost)
        logs.append({
            "car": pick(rec.car)[:end], "block": pick(rec.block)[:end], "slide": pick(rec.slide)[:end],
            "contact": pick(rec.contact)[:end], "command": pick(rec.command)[:end],
            "best_cost": pick(rec.best_cost)[:end], "stopped": pick(rec.stopped)[:end],
            "success": bool(final.success[i] if batched else final.success), "lost": lost,
            "lost_reason": LOST_REASONS[lost], "steps": end,
        })
    return logs


def score(log: dict, path: np.ndarray, tolerance: float = 0.03) -> dict:
    """Thesis metrics of one log (see :mod:`pushjax.metrics`)."""
    m = metrics.episode_metrics(log["block"][:, :2], log["slide"], path, log["lost"] != 0, tolerance)
    m.update(steps=log["steps"], lost_reason=log["lost_reason"], reached_goal=log["success"],
             stopped_commands=int(np.sum(log["stopped"])))
    return m
