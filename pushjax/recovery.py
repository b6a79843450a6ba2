"""Recovery when the block is lost (the thesis does not replan): detect, re-approach, replan, continue.

    rec = Recovery(loop, settings)                 # loop: a single-loop ClosedLoop on the scene
    result = rec.run(path, offset=0.08)            # path (N, 2|3) m; result["metrics"]["success"]

A push that ends without reaching the goal (the simulator reports the block lost, or time runs out)
starts an attempt, at most ``max_attempts``:

1. choose the block face to push: of its four face normals, the one closest to the bearing to the goal;
2. re-approach in the simulator: reverse straight, a Dubins path (minimum radius ``turn_radius``) to a
   staging pose ``standoff`` m behind the pre-push pose, then straight in to the pre-push pose, where
   the bumper face is ``sim.gap`` m behind the block face (the reset's geometry). The manoeuvre is
   checked against the block's footprint first; the car follows it by pure pursuit (rear axle);
3. replan the block path from its current pose to the goal with the lattice planner;
4. push again with the closed loop from the simulator's current state.

Returns the concatenated log (every phase, in order) and metrics (success, attempts, PTE and DFC of
the pushing phases against their own references, goal error).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

from pushjax import metrics
from pushjax.closed_loop import ClosedLoop, default_max_time, score
from pushjax.paths import Reference
from pushjax.planning import planner as planner_lib

TWO_PI = 2.0 * math.pi


@dataclasses.dataclass(frozen=True)
class RecoveryConfig:
    """Settings of the re-approach manoeuvre (lengths m, speeds m/s, times s)."""

    max_attempts: int = 3
    speed: float = 0.4  # approach speed
    backoffs: tuple = (0.4, 0.8, 0.0)  # reverse distances tried in order, m (0: drive off forwards)
    standoffs: tuple = (0.6, 1.0, 1.5)  # staging distance behind the pre-push pose, m
    turn_radius: float | None = None  # Dubins radius, m; None: 1.25 x the car's minimum
    lookahead: float = 0.25  # pure pursuit, m
    clearance: float = 0.04  # margin around the block when checking the manoeuvre, m
    approach_time: float = 40.0  # s, give up an approach after this long

    def __post_init__(self):
        if self.max_attempts < 0:
            raise ValueError(f"max_attempts={self.max_attempts} must be >= 0")
        if not self.backoffs or not all(math.isfinite(b) and b >= 0 for b in self.backoffs):
            raise ValueError(f"backoffs={self.backoffs} must be distances >= 0 m, at least one")
        for name in ("speed", "lookahead", "approach_time"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}={getattr(self, name)} must be > 0")
        if self.turn_radius is not None and not self.turn_radius > 0:
            raise ValueError(f"turn_radius={self.turn_radius} must be > 0 m")


# ----- Dubins paths (rear axle, forward only) ---------------------------------------------------
def _mod2pi(a: float) -> float:
    r = a % TWO_PI
    return 0.0 if r > TWO_PI - 1e-9 else r  # rounding below 0 is no full turn


_EPS = 1e-9  # tangency cases (p = 0) must survive rounding


def dubins_words(start, goal, radius: float) -> list[tuple[str, tuple[float, float, float]]]:
    """Candidate Dubins paths from ``start`` to ``goal`` poses (x, y, theta): ``(word, (t, p, q))``
    with segment lengths in units of ``radius`` (L = left arc, R = right arc, S = straight).
    Infeasible words are left out; callers verify the end pose by integration (:func:`dubins_poses`)."""
    dx, dy = goal[0] - start[0], goal[1] - start[1]
    d = math.hypot(dx, dy) / radius
    th = math.atan2(dy, dx) if d > 1e-12 else 0.0
    a, b = _mod2pi(start[2] - th), _mod2pi(goal[2] - th)
    sa, sb, ca, cb, cab = math.sin(a), math.sin(b), math.cos(a), math.cos(b), math.cos(a - b)
    out = []
    p2 = 2 + d * d - 2 * cab + 2 * d * (sa - sb)
    if p2 >= -_EPS:
        tmp = math.atan2(cb - ca, d + sa - sb)
        out.append(("LSL", (_mod2pi(-a + tmp), math.sqrt(max(p2, 0.0)), _mod2pi(b - tmp))))
    p2 = 2 + d * d - 2 * cab + 2 * d * (sb - sa)
    if p2 >= -_EPS:
        tmp = math.atan2(ca - cb, d - sa + sb)
        out.append(("RSR", (_mod2pi(a - tmp), math.sqrt(max(p2, 0.0)), _mod2pi(-b + tmp))))
    p2 = -2 + d * d + 2 * cab + 2 * d * (sa + sb)
    if p2 >= -_EPS:
        p = math.sqrt(max(p2, 0.0))
        tmp = math.atan2(-ca - cb, d + sa + sb) - math.atan2(-2.0, p)
        out.append(("LSR", (_mod2pi(-a + tmp), p, _mod2pi(-b + tmp))))
    p2 = -2 + d * d + 2 * cab - 2 * d * (sa + sb)
    if p2 >= -_EPS:
        p = math.sqrt(max(p2, 0.0))
        tmp = math.atan2(ca + cb, d - sa - sb) - math.atan2(2.0, p)
        out.append(("RSL", (_mod2pi(a - tmp), p, _mod2pi(b - tmp))))
    c = (6 - d * d + 2 * cab + 2 * d * (sa - sb)) / 8
    if abs(c) <= 1 + _EPS:
        p = _mod2pi(TWO_PI - math.acos(max(-1.0, min(1.0, c))))
        t = _mod2pi(a - math.atan2(ca - cb, d - sa + sb) + p / 2)
        out.append(("RLR", (t, p, _mod2pi(a - b - t + p))))
    c = (6 - d * d + 2 * cab + 2 * d * (sb - sa)) / 8
    if abs(c) <= 1 + _EPS:
        p = _mod2pi(TWO_PI - math.acos(max(-1.0, min(1.0, c))))
        t = _mod2pi(-a - math.atan2(ca - cb, d + sa - sb) + p / 2)
        out.append(("LRL", (t, p, _mod2pi(b - a - t + p))))
    return out


def dubins_poses(start, word: str, lengths, radius: float, spacing: float = 0.01) -> np.ndarray:
    """Poses ``(M, 3)`` along a Dubins word from ``start``, every ``spacing`` m (ends included)."""
    pose = np.array(start, dtype=float)
    out = [pose.copy()]
    for kind, u in zip(word, lengths):
        seg = u * radius
        n = max(1, int(math.ceil(seg / spacing)))
        k = {"L": 1.0 / radius, "R": -1.0 / radius, "S": 0.0}[kind]
        for _ in range(n):
            ds = seg / n
            if k == 0.0:
                pose = pose + [ds * math.cos(pose[2]), ds * math.sin(pose[2]), 0.0]
            else:
                th1 = pose[2] + k * ds
                pose = np.array(
                    [
                        pose[0] + (math.sin(th1) - math.sin(pose[2])) / k,
                        pose[1] - (math.cos(th1) - math.cos(pose[2])) / k,
                        th1,
                    ]
                )
            out.append(pose.copy())
    return np.array(out)


def straight_poses(start, length: float, spacing: float = 0.01) -> np.ndarray:
    """Poses along a straight line of ``length`` m (negative: backwards) from ``start``."""
    n = max(1, int(math.ceil(abs(length) / spacing)))
    s = np.linspace(0.0, length, n + 1)
    return np.column_stack(
        [start[0] + s * math.cos(start[2]), start[1] + s * math.sin(start[2]), np.full(n + 1, start[2])]
    )


# ----- geometry ---------------------------------------------------------------------------------
def _offset(pose, ahead: float) -> np.ndarray:
    """Poses ``(..., 3)`` moved ``ahead`` m along their own heading."""
    pose = np.asarray(pose, dtype=float)
    return np.concatenate(
        [pose[..., :2] + ahead * np.stack([np.cos(pose[..., 2]), np.sin(pose[..., 2])], -1), pose[..., 2:]], axis=-1
    )


def push_heading(block, goal_xy) -> float:
    """The face normal of the square block (yaw + k pi/2) closest to the bearing from block to goal."""
    bearing = math.atan2(goal_xy[1] - block[1], goal_xy[0] - block[0])
    faces = block[2] + np.arange(4) * (math.pi / 2)
    diff = np.abs((faces - bearing + math.pi) % TWO_PI - math.pi)
    return float((faces[int(np.argmin(diff))] + math.pi) % TWO_PI - math.pi)


class Recovery:
    """Closed loop with re-approach and replanning on ``loop.env``; ``settings`` give planner and scene."""

    def __init__(
        self, loop: ClosedLoop, settings, config: RecoveryConfig = RecoveryConfig(), planner: Callable | None = None
    ):
        self.loop, self.settings, self.config = loop, settings, config
        self.env = loop.env
        car = self.env.scene.car
        self.radius = config.turn_radius or 1.25 * car.wheelbase / math.tan(car.max_steer)
        # The car origin sits this far behind the block centre at the pre-push pose (as at reset).
        self.standback = self.env.scene.bumper_offset + self.env.sim.gap + 0.5 * self.env.scene.block_side
        self._planner = planner  # given: used for every plan; None: built per map extent
        self._planners: dict = {}  # extent -> planner on an empty map over it

    # ----- planning -------------------------------------------------------------------------------
    def _planner_for(self, extent):
        """The given planner, else one on an empty map over ``extent``: a cached one whose map holds
        ``extent`` (so a later run or attempt reuses its compiled search), or a new one."""
        if self._planner is not None:
            return self._planner
        for (x0, x1, y0, y1), planner in self._planners.items():
            if x0 <= extent[0] and extent[1] <= x1 and y0 <= extent[2] and extent[3] <= y1:
                return planner
        planner = self._planners[tuple(extent)] = planner_lib.planner_from_settings(self.settings, extent=extent)
        return planner

    def plan_block_path(self, start, goal_xy, extent) -> np.ndarray | None:
        """Block path (N, 3) from pose ``start`` to ``goal_xy`` with the lattice planner on a map over
        ``extent`` (x_min, x_max, y_min, y_max) m, or None when it finds none. Raises ValueError when
        start or goal lie off the planner's map or the start is in collision."""
        plan = self._planner_for(extent).plan(tuple(float(v) for v in start), tuple(float(v) for v in goal_xy))
        if not plan.found:
            return None
        # The planner snaps start and goal to its lattice: begin at the block, end at the goal itself.
        return np.vstack(
            [
                [start[0], start[1], plan.block_path[0, 2]],
                plan.block_path,
                [goal_xy[0], goal_xy[1], plan.block_path[-1, 2]],
            ]
        )

    def _collides(self, car_poses: np.ndarray, block) -> bool:
        """True where the car footprint (chassis and bumper, origin poses (M, 3)) comes within
        ``clearance`` of the block (its circumscribed circle)."""
        sc = self.env.scene
        x0, x1 = -0.5 * sc.chassis_size[0], sc.bumper_offset
        y1 = 0.5 * max(sc.chassis_size[1], sc.bumper_length)
        r = sc.block_side / math.sqrt(2.0) + self.config.clearance
        c, s = np.cos(car_poses[:, 2]), np.sin(car_poses[:, 2])
        dx, dy = block[0] - car_poses[:, 0], block[1] - car_poses[:, 1]
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        ex = lx - np.clip(lx, x0, x1)
        ey = ly - np.clip(ly, -y1, y1)
        return bool(np.any(ex * ex + ey * ey < r * r))

    def manoeuvre(self, car, block, heading: float):
        """(backoff m, forward rear-axle path (M, 3)) to the pre-push pose behind the face at ``heading``,
        the shortest collision-free one found, or None."""
        target = np.array([block[0], block[1], heading])
        pre = _offset(target, -self.standback)  # car origin at the pre-push pose
        rear_to_origin = self.env.scene.car.rear_to_origin
        for backoff in self.config.backoffs:
            back = straight_poses(car, -backoff)
            # Reversing only meets a block that lies behind the car; one at the bumper is left behind.
            behind = np.dot(np.asarray(block[:2]) - car[:2], [math.cos(car[2]), math.sin(car[2])]) < 0
            if behind and self._collides(back, block):
                continue
            start = _offset(back[-1], -rear_to_origin)  # rear axle after reversing
            best = None
            for standoff in self.config.standoffs:
                stage = _offset(pre, -standoff)
                goal = _offset(stage, -rear_to_origin)
                for word, lengths in dubins_words(start, goal, self.radius):
                    poses = dubins_poses(start, word, lengths, self.radius)
                    if (
                        np.hypot(*(poses[-1, :2] - goal[:2])) > 1e-3
                        or abs((poses[-1, 2] - goal[2] + math.pi) % TWO_PI - math.pi) > 1e-3
                    ):
                        continue  # not a solution for this geometry
                    if self._collides(_offset(poses, rear_to_origin), block):
                        continue
                    length = sum(lengths) * self.radius + standoff
                    if best is None or length < best[0]:
                        final = straight_poses(goal, standoff)
                        best = (length, np.vstack([poses, final[1:]]))
                if best is not None:
                    return backoff, best[1]
        return None

    # ----- driving --------------------------------------------------------------------------------
    def drive(self, state, backoff: float, path: np.ndarray) -> tuple[object, dict, bool]:
        """Reverses ``backoff`` m, then follows ``path`` (rear-axle poses) by pure pursuit until the car
        reaches its end. Returns (env state, log, reached). One ``env.step`` per control period."""
        cfg, env = self.config, self.env
        car_p = env.scene.car
        dt = env.sim.control_dt
        rows = {k: [] for k in ("car", "block", "observed", "slide", "contact", "command")}
        start = np.asarray(state.obs.car, dtype=float)
        s_path = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path[:, :2], axis=0).T))])
        end_dir = np.array([math.cos(path[-1, 2]), math.sin(path[-1, 2])])
        reversing, progress, reached = backoff > 0, 0.0, False
        for _ in range(int(math.ceil(cfg.approach_time / dt))):
            car = np.asarray(state.obs.car, dtype=float)
            if reversing:
                travelled = np.dot(car[:2] - start[:2], [math.cos(start[2]), math.sin(start[2])])
                reversing = travelled > -backoff
                command = np.array([-cfg.speed, 0.0]) if reversing else np.zeros(2)
            if not reversing:
                rear = _offset(car, -car_p.rear_to_origin)
                lo, hi = np.searchsorted(s_path, [progress - 0.1, progress + 0.6])
                near = lo + int(np.argmin(np.hypot(*(path[lo:hi, :2] - rear[:2]).T))) if hi > lo else len(path) - 1
                progress = max(progress, s_path[near])
                # Done on the final straight, once the rear axle crosses the end pose's normal line.
                if progress >= s_path[-1] - cfg.lookahead and np.dot(rear[:2] - path[-1, :2], end_dir) >= 0.0:
                    reached = True
                    break
                aim = progress + cfg.lookahead
                if aim > s_path[-1]:  # beyond the end: continue straight along the final heading
                    tx, ty = path[-1, :2] + (aim - s_path[-1]) * end_dir
                else:
                    tx, ty = np.interp(aim, s_path, path[:, 0]), np.interp(aim, s_path, path[:, 1])
                alpha = math.atan2(ty - rear[1], tx - rear[0]) - car[2]
                ld = max(math.hypot(tx - rear[0], ty - rear[1]), 1e-6)
                steer = math.atan2(2.0 * car_p.wheelbase * math.sin(alpha), ld)
                command = np.array([cfg.speed, float(np.clip(steer, -car_p.max_steer, car_p.max_steer))])
            state = env.step(state.replace(done=np.zeros((), bool)), command)
            for k, v in (
                ("car", state.obs.car),
                ("block", state.obs.block),
                ("observed", state.obs.block),
                ("slide", state.obs.slide),
                ("contact", state.obs.contact),
                ("command", command),
            ):
                rows[k].append(np.asarray(v))
        # Stop, and restart the contact bookkeeping: the pushing phase starts like a reset.
        state = env.step(state.replace(done=np.zeros((), bool)), np.zeros(2))
        state = state.replace(last_contact=state.time, lost=np.zeros((), np.int32), done=np.zeros((), bool))
        log = {
            k: np.array(v)
            if v
            else np.zeros((0,) + ((3,) if k in ("car", "block", "observed") else (2,) if k == "command" else ()))
            for k, v in rows.items()
        }
        return state, log, reached

    # ----- the whole run --------------------------------------------------------------------------
    def run(self, path, offset: float = 0.0, heading: float = 0.0, max_time: float | None = None) -> dict:
        """Pushes along ``path (N, 2|3)`` from a reset with ``offset`` m / ``heading`` rad, recovering
        up to ``max_attempts`` times. ``max_time`` (s) limits each push; None gives each push the
        default for its own path (:func:`~pushjax.closed_loop.default_max_time`), so a short replanned
        push to a nearby goal gets a short limit. Returns ``{"log", "phases", "metrics"}``."""
        path = np.asarray(path, dtype=float)
        goal = path[-1, :2]
        tol = self.loop.tol
        margin = 3.0
        phases = []

        def push(reference_points, **kw):
            ref = Reference.from_points(reference_points)
            limit = max_time or default_max_time(ref, self.loop.mpc.config.speed)
            log = self.loop.run(ref, max_time=limit, **kw)[0]
            phases.append(
                {
                    "kind": "push",
                    "log": log,
                    "reference": np.asarray(reference_points),
                    "metrics": score(log, np.asarray(reference_points), tol),
                }
            )
            return log

        log = push(path, offset=offset, heading=heading)
        state = log["final_state"]  # where the world is now: after the last push, or the last approach
        attempts = 0
        while not log["success"] and attempts < self.config.max_attempts:
            attempts += 1
            block = np.asarray(state.obs.block, dtype=float)
            if np.hypot(*(block[:2] - goal)) <= tol:
                break  # at the goal after all (the loss came on arrival)
            heading_b = push_heading(block, goal)
            # the map holds the path, the origin and the block where it is now, with a margin, in
            # whole metres so that later attempts and runs mostly reuse one planner
            xs, ys = np.append(path[:, 0], (0.0, block[0])), np.append(path[:, 1], (0.0, block[1]))
            extent = (
                math.floor(xs.min() - margin),
                math.ceil(xs.max() + margin),
                math.floor(ys.min() - margin),
                math.ceil(ys.max() + margin),
            )
            try:
                new_path, why = (
                    self.plan_block_path((block[0], block[1], heading_b), goal, extent),
                    "no plan to the goal",
                )
            except ValueError as e:  # the block's pose is in collision on the planner's map, or off it
                new_path, why = None, f"no plan to the goal: {e}"
            move = self.manoeuvre(np.asarray(state.obs.car, dtype=float), block, heading_b)
            if new_path is None or move is None:
                phases.append(
                    {"kind": "give-up", "log": None, "why": why if new_path is None else "no collision-free approach"}
                )
                break
            state, alog, reached = self.drive(state, *move)
            phases.append({"kind": "approach", "log": alog, "reached": reached, "backoff_m": move[0]})
            if not reached:
                continue  # the next attempt starts where this approach stopped
            log = push(new_path, env_state=state)
            state = log["final_state"]
        success = bool(log["success"])
        return {
            "log": _concatenate(phases),
            "phases": phases,
            "metrics": _metrics(phases, goal, success, attempts, self.env.sim.control_dt),
        }


def _concatenate(phases: list[dict]) -> dict:
    """One log over every phase: arrays stacked in time plus ``phase (T,)``, the phase index."""
    keys = ("car", "block", "observed", "slide", "contact", "command")
    logs = [(i, p["log"]) for i, p in enumerate(phases) if p.get("log") is not None]
    out = {k: np.concatenate([np.asarray(lg[k]) for _, lg in logs]) for k in keys}
    out["phase"] = np.concatenate([np.full(len(lg["car"]), i) for i, lg in logs])
    return out


def _metrics(phases, goal, success, attempts, dt) -> dict:
    pushes = [p for p in phases if p["kind"] == "push"]
    blocks = [p["log"]["block"] for p in pushes]
    dist = np.concatenate([metrics.distance_to_path(b[:, :2], p["reference"]) for b, p in zip(blocks, pushes)])
    slide = np.concatenate([p["log"]["slide"] for p in pushes])
    last = next(p["log"] for p in reversed(phases) if p.get("log") is not None and "block" in p["log"])
    steps = sum(len(p["log"]["car"]) for p in phases if p.get("log") is not None)
    return {
        "success": success,
        "attempts": attempts,
        "pushes": len(pushes),
        "goal_error_m": float(np.hypot(*(last["block"][-1, :2] - goal))),
        "pte_m": float(dist.mean()),
        "pte_std_m": float(dist.std()),
        "dfc_m": float(np.abs(slide).mean()),
        "dfc_std_m": float(np.abs(slide).std()),
        "first_push": pushes[0]["metrics"],
        "time_s": steps * dt,
        "phases": [
            {
                "kind": p["kind"],
                "steps": len(p["log"]["car"]) if p.get("log") is not None else 0,
                **(
                    {"lost_reason": p["log"]["lost_reason"], "success": p["log"]["success"]}
                    if p["kind"] == "push"
                    else {}
                ),
                **({"reached": p["reached"]} if p["kind"] == "approach" else {}),
                **({"why": p["why"]} if p["kind"] == "give-up" else {}),
            }
            for p in phases
        ],
    }
