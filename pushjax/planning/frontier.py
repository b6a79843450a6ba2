"""Jit-compiled queries on a :class:`~pushjax.planning.lattice.Lattice`: search, goal test, heuristic
and path read-back in one compiled call, with one small array in and one out.

Two searches, both exact:

* ``frontier`` (the default on the CPU): A* with re-opening over fixed-capacity arrays. The open
  states are split in two stacks: ``A`` holds those with ``f = g + h`` below a threshold
  ``thr``, ``P`` the rest. Each iteration pops up to ``batch`` states off ``A``, relaxes all their
  primitives at once (scatter-min into the dense cost-to-come), and pushes the improved successors
  onto ``A`` or ``P``. When ``A`` is empty, ``thr`` moves to ``min f over P + window`` and the states of
  ``P`` below it move to ``A``; only the used part of ``P`` is scanned. The loop stops when no open
  state has ``f`` below the best goal cost. The work per iteration is proportional to the batch,
  not to the map.
* ``wavefront`` (the default on accelerators): every iteration relaxes all primitives from all
  states (the dense sweep of :meth:`Lattice.search`), which maps well onto a GPU.

Both use the heuristic of :func:`cost_to_go_table`: the lattice's own cost to the goal region on an
obstacle-free map (turns included), a lower bound on every map of the same shape, so the searches stay
optimal while A* expands far fewer states than with the straight-line distance.

The path is read back on the device: the frontier search keeps, per state, the primitive of its last
improvement (its parent); the wavefront matches ``g[s] + cost == g[t]``. Only ``(best, iterations,
flags, steps, primitive ids)`` come back to the host.

Packed query ``(5 + (2r+1)^2,)`` int32: start (heading bin, row, column), the goal's cell (row,
column) and the goal cells in the ``(2r+1, 2r+1)`` window around it. Packed answer ``(6 + L,)``
int32: best cost (``INF``: none), iterations, flags (1: capacity exceeded, 2: path longer than ``L``
or unreadable), number of steps, expansions, goal state, then the primitive ids from the goal back to
the start.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

INF = (1 << 30) - 1
FLAG_CAPACITY, FLAG_PATH = 1, 2
HEADER = 6


def goal_radius_cells(tolerance_cells: float) -> float:
    """Radius (cells) round the goal's cell that holds every goal cell: those whose centre lies within
    the tolerance of the goal point, or the nearest ones when none does."""
    return max(tolerance_cells, 0.5 * math.sqrt(2.0)) + 0.5 * math.sqrt(2.0) + 1e-6


_CACHE: dict = {}


def lattice_key(lat) -> tuple:
    """Everything the compiled queries and the heuristic table depend on: planners with equal keys
    share them (compiled once per process, not once per planner)."""
    swept = tuple(tuple(map(tuple, c.tolist())) for c in lat.swept)
    return (
        lat.prims.num_headings,
        lat.prims.resolution,
        lat.shape,
        tuple(lat.start.tolist()),
        tuple(lat.end.tolist()),
        tuple(lat.dx.tolist()),
        tuple(lat.dy.tolist()),
        tuple(lat.cost.tolist()),
        swept,
        lat.min_cost_per_m,
    )


def cached(kind, lat, *params, build):
    """``build()`` once per (kind, lattice key, params) in this process."""
    key = (kind, lattice_key(lat)) + params
    if key not in _CACHE:
        _CACHE[key] = build()
    return _CACHE[key]


def _cumsum(x):
    """Inclusive prefix sum along the last axis. (A log-depth ``lax.associative_scan`` runs faster on
    long rows on the CPU but compiles seconds slower; the long ones here are rare.)"""
    return jnp.cumsum(x.astype(jnp.int32), axis=-1)


def cost_to_go_table(lat, radius_cells: float, max_sweeps: int = 40) -> jax.Array:
    """The table of :func:`build_cost_to_go_table`, computed once per lattice and goal radius."""
    return cached(
        "table",
        lat,
        float(radius_cells),
        int(max_sweeps),
        build=lambda: build_cost_to_go_table(lat, radius_cells, max_sweeps),
    )


def build_cost_to_go_table(lat, radius_cells: float, max_sweeps: int = 40) -> jax.Array:
    """Admissible heuristic table ``(n, 2H-1, 2W-1)`` int32 by offset to the goal cell.

    ``T[b, dj + H-1, di + W-1]`` is a lower bound on the lattice cost from heading ``b`` at offset
    ``(dj, di)`` cells from the goal's cell to any cell within ``radius_cells`` of it, on an
    obstacle-free box of twice the map's size (every path on the map, offsets to the goal included,
    lies in that box). It starts from the straight-line bound and takes up to ``max_sweeps``
    Bellman-Ford sweeps ``T <- max(T, min_k cost_k + T[succ_k])`` (all moves inside the box): each sweep
    keeps it a lower bound, and with enough sweeps it is the exact free-space cost.
    """
    n = lat.prims.num_headings
    h, w = lat.shape
    bh, bw = 2 * h - 1, 2 * w - 1
    m = int(max(np.abs(lat.dx).max(), np.abs(lat.dy).max()))
    jj, ii = np.mgrid[-(h - 1) : h, -(w - 1) : w]
    dist = np.hypot(ii, jj)
    goal = dist <= radius_cells
    euclid = np.minimum(
        np.floor(np.maximum(dist - radius_cells, 0.0) * lat.prims.resolution * lat.min_cost_per_m * (1 - 1e-9)), INF
    ).astype(np.int32)
    euclid[goal] = 0
    # start cells of each primitive whose swept cells stay inside the box, per (heading, slot)
    tab = Tables(lat)
    rows = np.zeros((n, tab.S, 8), np.int32)  # end, dy, dx, cost, j0, j1, i0, i1 (j0 = j1: no move)
    for b in range(n):
        for slot, k in enumerate(tab.out_k[b]):
            if k < 0:
                continue
            cells = lat.swept[k]
            rows[b, slot] = (
                lat.end[k],
                lat.dy[k],
                lat.dx[k],
                lat.cost[k],
                max(0, -cells[:, 2].min()),
                bh - max(0, cells[:, 2].max()),
                max(0, -cells[:, 1].min()),
                bw - max(0, cells[:, 1].max()),
            )
    rows_dev = jnp.asarray(rows)
    goal_dev = jnp.asarray(goal)
    jj = lax.broadcasted_iota(jnp.int32, (bh, bw), 0)
    ii = lax.broadcasted_iota(jnp.int32, (bh, bw), 1)

    def sweep(t):
        tp = jnp.pad(t, ((0, 0), (m, m), (m, m)), constant_values=INF)

        def layer(b, new):
            def move(slot, best):
                e, dy, dx, c, j0, j1, i0, i1 = (rows_dev[b, slot, x] for x in range(8))
                cand = lax.dynamic_slice(tp, (e, m + dy, m + dx), (1, bh, bw))[0] + c
                ok = (jj >= j0) & (jj < j1) & (ii >= i0) & (ii < i1)
                return jnp.minimum(best, jnp.where(ok, cand, INF))

            best = lax.fori_loop(0, tab.S, move, jnp.full((bh, bw), INF, jnp.int32))
            return lax.dynamic_update_index_in_dim(new, best, b, 0)

        new = lax.fori_loop(0, n, layer, jnp.zeros_like(t))
        return jnp.where(goal_dev[None], 0, jnp.maximum(t, new))

    @jax.jit
    def build(t0):
        def body(state):
            t, _, it = state
            new = sweep(t)
            return new, jnp.any(new != t), it + 1

        t, _, _ = lax.while_loop(
            lambda s: s[1] & (s[2] < max_sweeps), body, (t0, jnp.asarray(True), jnp.asarray(0, jnp.int32))
        )
        return t

    return build(jnp.asarray(np.broadcast_to(euclid, (n, bh, bw)).copy()))


class Tables:
    """Static per-heading move tables of a lattice (numpy)."""

    def __init__(self, lat):
        n = lat.prims.num_headings
        h, w = lat.shape
        hw = h * w
        outs = [np.flatnonzero(lat.start == b) for b in range(n)]
        ins = [np.flatnonzero(lat.end == b) for b in range(n)]
        self.S = max(1, max(len(o) for o in outs))
        self.R = max(1, max(len(i) for i in ins))
        self.out_k = np.full((n, self.S), -1, np.int64)
        self.in_k = np.full((n, self.R), -1, np.int64)
        for b in range(n):
            self.out_k[b, : len(outs[b])] = outs[b]
            self.in_k[b, : len(ins[b])] = ins[b]
        # flat index change of each primitive (start state -> end state); never wraps for a move that
        # starts and ends inside the map
        self.offset = ((lat.end - lat.start) * hw + lat.dy * w + lat.dx).astype(np.int64)
        self.out_offset = np.where(self.out_k >= 0, self.offset[np.maximum(self.out_k, 0)], 0)

    def start_costs(self, lat, costs: np.ndarray) -> np.ndarray:
        """Move costs ``(n H W, S)`` int32 by start state and slot (``INF``: blocked, no such slot, or
        the end leaves the map), from :meth:`Lattice.edge_costs` ``(P, H, W)`` by end cell."""
        n = lat.prims.num_headings
        h, w = lat.shape
        out = np.full((n, h, w, self.S), INF, np.int32)
        for b in range(n):
            for s, k in enumerate(self.out_k[b]):
                if k < 0:
                    continue
                dx, dy = int(lat.dx[k]), int(lat.dy[k])
                j0, j1, i0, i1 = max(0, -dy), min(h, h - dy), max(0, -dx), min(w, w - dx)
                if j0 < j1 and i0 < i1:
                    out[b, j0:j1, i0:i1, s] = costs[k, j0 + dy : j1 + dy, i0 + dx : i1 + dx]
        return out.reshape(n * h * w, self.S)


def _unpack(q, n, h, w, r):
    win = q[5:].reshape(2 * r + 1, 2 * r + 1) > 0
    return q[0], q[1], q[2], q[3], q[4], win


def make_frontier_query(
    lat,
    tables: Tables,
    r: int,
    batch: int = 128,
    capacity: int = 65536,
    window: int | None = None,
    max_steps: int = 4096,
):
    """``query(start_costs (N, S), table, q) -> answer``, jitted (see the module docstring); one per
    lattice and parameters in this process."""
    return cached(
        "frontier",
        lat,
        r,
        batch,
        capacity,
        window,
        max_steps,
        build=lambda: _frontier_query(lat, tables, r, batch, capacity, window, max_steps),
    )


def _frontier_query(lat, tables, r, batch, capacity, window, max_steps):
    n = lat.prims.num_headings
    h, w = lat.shape
    hw, N = h * w, n * h * w
    bh, bw = 2 * h - 1, 2 * w - 1
    P = len(lat.cost)
    K, KS, C, L = batch, batch * tables.S, capacity, max_steps
    if window is None:  # f bucket width: a long primitive's cost
        window = int(np.max(lat.cost))
    if KS > C:
        raise ValueError(f"capacity={capacity} must hold one batch of successors ({KS})")
    out_offset = np.asarray(tables.out_offset, np.int32)
    out_k = np.asarray(np.maximum(tables.out_k, 0), np.int32)
    offset = np.asarray(tables.offset, np.int32)
    wd = 2 * r + 1

    def query(cs, table, q):
        b0, j0, i0, gj, gi, win = _unpack(q, n, h, w, r)
        winf = win.reshape(-1)
        tf = table.reshape(-1)
        s0 = (b0 * h + j0) * w + i0

        def split(s):
            b = s // hw
            rem = s - b * hw
            j = rem // w
            return b, j, rem - j * w

        def heur(s):
            b, j, i = split(s)
            return tf[(b * bh + j - gj + h - 1) * bw + i - gi + w - 1]

        def goal(s):
            _, j, i = split(s)
            dj, di = j - gj + r, i - gi + r
            inside = (dj >= 0) & (dj < wd) & (di >= 0) & (di < wd)
            return inside & winf[jnp.clip(dj, 0, wd - 1) * wd + jnp.clip(di, 0, wd - 1)]

        lane = jnp.arange(K, dtype=jnp.int32)
        slot_k = jnp.asarray(out_k)
        slot_off = jnp.asarray(out_offset)

        def make_refill(size):
            def refill(args):
                A, cnt_a, Pq, cnt_p, thr, pmin, best, G = args
                seg = Pq[:, :size]
                live = (jnp.arange(size) < cnt_p) & (seg[2] < best) & ((G[jnp.minimum(seg[0], N)] >> 1) == seg[1])
                f = jnp.where(live, seg[2], INF)
                thr = jnp.min(f) + window
                to_a = live & (f < thr)
                stay = live & ~to_a
                rk = _cumsum(jnp.stack([to_a, stay])) - 1
                A = A.at[:, jnp.where(to_a, rk[0], C)].set(seg[:2], mode="drop")
                Pq = Pq.at[:, jnp.where(stay, rk[1], C)].set(seg, mode="drop")
                return A, rk[0, -1] + 1, Pq, rk[1, -1] + 1, thr, jnp.min(jnp.where(stay, f, INF)), best, G

            return refill

        sizes = [s for s in (1024, 8192) if s < C] + [C]
        refills = [make_refill(s) for s in sizes]
        bounds = jnp.asarray(sizes[:-1], jnp.int32)

        def refill(args):
            return lax.switch(jnp.sum(args[3] > bounds), refills, args)

        def cond(st):
            cnt_a, pmin, best, flags = st[3], st[6], st[7], st[10]
            return ((cnt_a > 0) | (pmin < best)) & (flags == 0)

        def body(st):
            G, stamp, A, cnt_a, Pq, cnt_p, pmin, best, thr, it, flags, prev_t, prev_g, nexp, bstate = st
            G = G.at[prev_t].set(2 * prev_g, mode="drop")  # last iteration's improvements are final now
            A, cnt_a, Pq, cnt_p, thr, pmin, _, _ = lax.cond(
                cnt_a == 0, refill, lambda a: a, (A, cnt_a, Pq, cnt_p, thr, pmin, best, G)
            )
            first = jnp.maximum(cnt_a - K, 0)
            blk = lax.dynamic_slice(A, (0, first), (2, K))
            s, gs = jnp.minimum(blk[0], N - 1), blk[1]
            valid = (lane < cnt_a - first) & ((G[s] >> 1) == gs) & (gs + heur(s) < best)
            cnt_a = first
            b = s // hw
            c = cs[s]
            ok = valid[:, None] & (c < INF)
            t = jnp.where(ok, s[:, None] + slot_off[b], N).reshape(-1)
            ng = jnp.where(ok, gs[:, None] + c, INF).reshape(-1)
            ok = ok.reshape(-1)
            # G holds 2 g, odd while tentative: a strictly better candidate wins the scatter-min
            G = G.at[t].min(2 * ng + 1, mode="drop")
            imp = ok & (G[t] == 2 * ng + 1)
            uid = (it * P + slot_k[b]).reshape(-1)  # one winner per target; its primitive is the parent
            stamp = stamp.at[jnp.where(imp, t, N)].max(uid, mode="drop")
            imp = imp & (stamp[t] == uid)
            tc = jnp.minimum(t, N - 1)
            at_goal = imp & goal(tc)
            gq = jnp.where(at_goal, ng, INF)
            am = jnp.argmin(gq)
            bstate = jnp.where(gq[am] < best, tc[am], bstate)
            best = jnp.minimum(best, gq[am])
            nf = ng + heur(tc)
            prev_t, prev_g = jnp.where(imp, t, N), ng
            ins = imp & ~at_goal & (nf < best)
            to_a = ins & (nf < thr)
            to_p = ins & ~to_a
            rk = _cumsum(jnp.stack([to_a, to_p])) - 1
            A = A.at[:, jnp.where(to_a, cnt_a + rk[0], C)].set(jnp.stack([t, ng]), mode="drop")
            Pq = Pq.at[:, jnp.where(to_p, cnt_p + rk[1], C)].set(jnp.stack([t, ng, nf]), mode="drop")
            cnt_a = cnt_a + rk[0, -1] + 1
            cnt_p = cnt_p + rk[1, -1] + 1
            flags = flags | jnp.where((cnt_a > C) | (cnt_p > C), FLAG_CAPACITY, 0)
            pmin = jnp.minimum(pmin, jnp.min(jnp.where(to_p, nf, INF)))
            return (
                G,
                stamp,
                A,
                cnt_a,
                Pq,
                cnt_p,
                pmin,
                best,
                thr,
                it + 1,
                flags,
                prev_t,
                prev_g,
                nexp + jnp.sum(valid),
                bstate,
            )

        zero = jnp.asarray(0, jnp.int32)
        G = jnp.full((N + 1,), 2 * INF, jnp.int32).at[s0].set(0)
        stamp = jnp.full((N + 1,), -1, jnp.int32)
        A = jnp.full((2, C), N, jnp.int32).at[:, 0].set(jnp.stack([s0, zero]))
        Pq = jnp.full((3, C), INF, jnp.int32)
        best0 = jnp.where(goal(s0), 0, INF).astype(jnp.int32)
        st = (
            G,
            stamp,
            A,
            jnp.asarray(1, jnp.int32),
            Pq,
            zero,
            jnp.asarray(INF, jnp.int32),
            best0,
            heur(s0) + window,
            zero,
            zero,
            jnp.full((KS,), N, jnp.int32),
            jnp.zeros((KS,), jnp.int32),
            zero,
            s0,
        )
        st = lax.while_loop(cond, body, st)
        stamp, best, iters, flags, nexp, bstate = st[1], st[7], st[9], st[10], st[13], st[14]
        offs = jnp.asarray(offset)

        def wcond(ws):
            t, k, _, fl = ws
            return (t != s0) & (k < L) & (fl == 0)

        def wbody(ws):
            t, k, ks, fl = ws
            u = stamp[t]
            p = u % P
            bad = u < 0
            return (jnp.where(bad, t, t - offs[p]), k + 1, ks.at[k].set(p), jnp.where(bad, FLAG_PATH, 0))

        t_end = jnp.where(best < INF, bstate, s0)
        t, k, ks, fl = lax.while_loop(wcond, wbody, (t_end, zero, jnp.full((L,), -1, jnp.int32), zero))
        flags = flags | fl | jnp.where(t != s0, FLAG_PATH, 0)
        return jnp.concatenate([jnp.stack([best, iters, flags, k, nexp, bstate]), ks])

    return jax.jit(query)


def wavefront(lat, costs, s0, goal_mask, heur):
    """Dense wavefront of :meth:`Lattice.search`: ``g (n, H, W)``, best goal cost, iterations.
    ``heur`` broadcasts to ``(n, H, W)``; ``s0`` = (heading bin, row, column)."""
    n = lat.prims.num_headings
    h, w = lat.shape
    m = int(max(np.abs(lat.dx).max(), np.abs(lat.dy).max()))
    groups = [np.flatnonzero(lat.end == b) for b in range(n)]
    heur = jnp.broadcast_to(heur, (n, h, w))
    g0 = jnp.full((n, h, w), INF, dtype=jnp.int32).at[s0[0], s0[1], s0[2]].set(0)

    def goal_best(g):
        return jnp.min(jnp.where(goal_mask[None], g, INF))

    def relax(g):
        gp = jnp.pad(g, ((0, 0), (m, m), (m, m)), constant_values=INF)
        rows = []
        for b in range(n):
            best = g[b]
            for k in groups[b]:
                sj, si = m - int(lat.dy[k]), m - int(lat.dx[k])
                best = jnp.minimum(best, gp[int(lat.start[k]), sj : sj + h, si : si + w] + costs[k])
            rows.append(best)
        return jnp.stack(rows)

    def body(state):
        g, best, _, it = state
        new = relax(g)
        best = jnp.minimum(best, goal_best(new))
        promising = (new < g) & (new + heur < best)
        return new, best, jnp.any(promising), it + 1

    state = (g0, goal_best(g0), jnp.asarray(True), jnp.asarray(0, jnp.int32))
    g, best, _, iters = lax.while_loop(lambda s: s[2], body, state)
    return g, best, iters


def make_wavefront_query(lat, tables: Tables, r: int, max_steps: int = 4096):
    """``query(costs (P, H, W), table, q) -> answer``, jitted: the dense wavefront with the table
    heuristic and the path read back on the device; one per lattice in this process."""
    return cached("wavefront", lat, r, max_steps, build=lambda: _wavefront_query(lat, tables, r, max_steps))


def _wavefront_query(lat, tables, r, max_steps):
    n = lat.prims.num_headings
    h, w = lat.shape
    L = max_steps
    in_k = np.maximum(tables.in_k, 0).astype(np.int32)
    in_ok = tables.in_k >= 0
    in_start = lat.start[in_k].astype(np.int32)
    in_dx, in_dy = lat.dx[in_k].astype(np.int32), lat.dy[in_k].astype(np.int32)

    def query(costs, table, q):
        b0, j0, i0, gj, gi, win = _unpack(q, n, h, w, r)
        heur = lax.dynamic_slice(table, (0, h - 1 - gj, w - 1 - gi), (n, h, w))
        mask = lax.dynamic_update_slice(jnp.zeros((h + 2 * r, w + 2 * r), bool), win, (gj, gi))[r : r + h, r : r + w]
        g, best, iters = wavefront(lat, costs, (b0, j0, i0), mask, heur)
        flat = jnp.argmin(jnp.where(mask[None], g, INF))
        ik, iok, ist, idx, idy = (jnp.asarray(a) for a in (in_k, in_ok, in_start, in_dx, in_dy))

        def wcond(ws):
            b, j, i, k, _, fl = ws
            return (g[b, j, i] > 0) & (k < L) & (fl == 0)

        def wbody(ws):
            b, j, i, k, ks, fl = ws
            sj, si, sb = j - idy[b], i - idx[b], ist[b]
            inside = iok[b] & (sj >= 0) & (sj < h) & (si >= 0) & (si < w)
            c = costs[ik[b], j, i]
            gs = g[sb, jnp.clip(sj, 0, h - 1), jnp.clip(si, 0, w - 1)]
            match = inside & (c < INF) & (gs + c == g[b, j, i])
            r_ = jnp.argmax(match)
            found = match[r_]
            return (
                jnp.where(found, sb[r_], b),
                jnp.where(found, sj[r_], j),
                jnp.where(found, si[r_], i),
                k + 1,
                ks.at[k].set(ik[b][r_]),
                jnp.where(found, 0, FLAG_PATH),
            )

        zero = jnp.asarray(0, jnp.int32)
        bg, jg, ig = jnp.unravel_index(flat, (n, h, w))
        bg, jg, ig = (jnp.where(best < INF, v, s).astype(jnp.int32) for v, s in ((bg, b0), (jg, j0), (ig, i0)))
        b, j, i, k, ks, fl = lax.while_loop(wcond, wbody, (bg, jg, ig, zero, jnp.full((L,), -1, jnp.int32), zero))
        flags = fl | jnp.where(g[b, j, i] > 0, FLAG_PATH, 0)
        return jnp.concatenate([jnp.stack([best, iters, flags, k, zero, flat.astype(jnp.int32)]), ks])

    return jax.jit(query)
