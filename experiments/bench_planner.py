"""Planning time of the jit lattice search against networkx A* and a plain heapq A* on the same lattice.

Map: ``--size`` m square at ``--resolution`` m with random rectangular obstacles, ``--headings`` bins,
the default stable primitives and the car-plus-block footprint. Every planner sees the same states,
moves and integer costs, and all must return the same optimal cost. JAX times are after compilation
(median of ``--repeats``) on ``jax.devices()[0]`` (CPU here; run the same script where JAX sees a GPU
to time that). Map preparation (inflation, move costs, heuristic table, graph building) is timed
separately.

The references are textbook A* with the straight-line heuristic. ``heapq_table_ms`` is the same heapq
A* given the planner's own (free-space lattice) heuristic, to show how much of the gain is the
heuristic. ``jax_plan_ms`` is ``Planner.plan`` end to end with the device's default search (frontier
A* on the CPU, dense wavefront elsewhere); ``jax_query_ms`` is its one compiled call alone; every
method of ``--methods`` is timed too (``plan_ms_<method>``).

    python -m experiments.bench_planner --out results/bench_planner
"""

from __future__ import annotations

import argparse
import heapq
import math
import platform
import statistics
import sys
import time

import numpy as np

from experiments import _common


def random_map(rng, size, res, count):
    from pushjax.planning import occupancy

    n = int(round(size / res))
    occ = np.zeros((n, n), bool)
    for _ in range(count):
        w, h = rng.uniform(0.2, 0.7, 2)
        x, y = rng.uniform(0, size, 2)
        occ[int(y / res) : int((y + h) / res), int(x / res) : int((x + w) / res)] = True
    occ[:, :1] = occ[:, -1:] = occ[:1] = occ[-1:] = True
    return occupancy.from_array(occ, res)


def heapq_astar(lat, costs, start, goal_mask, heur):
    """Textbook A* with a binary heap over the implicit lattice; returns the optimal cost units.
    ``heur``: (H, W) per cell, or a function of the state (b, j, i)."""
    hf = heur if callable(heur) else (lambda b, j, i: int(heur[j, i]))
    n = lat.prims.num_headings
    h, w = lat.shape
    by_start = [np.flatnonzero(lat.start == b) for b in range(n)]
    moves = [[(int(k), int(lat.end[k]), int(lat.dy[k]), int(lat.dx[k])) for k in ks] for ks in by_start]
    g = {start: 0}
    heap = [(hf(*start), 0, start)]
    closed = set()
    while heap:
        f, gs, s = heapq.heappop(heap)
        if s in closed:
            continue
        b, j, i = s
        if goal_mask[j, i]:
            return gs
        closed.add(s)
        for k, e, dy, dx in moves[b]:
            jj, ii = j + dy, i + dx
            if not (0 <= jj < h and 0 <= ii < w):
                continue
            c = costs[k, jj, ii]
            if c >= (1 << 30) - 1:
                continue
            t = (e, jj, ii)
            ng = gs + int(c)
            if ng < g.get(t, 1 << 62):
                g[t] = ng
                heapq.heappush(heap, (ng + hf(*t), ng, t))
    return None


def build_graph(lat, costs):
    import networkx as nx

    graph = nx.DiGraph()
    h, w = lat.shape
    for k in range(len(lat.cost)):
        jj, ii = np.nonzero(costs[k] < (1 << 30) - 1)
        sb, e, dy, dx, c = int(lat.start[k]), int(lat.end[k]), int(lat.dy[k]), int(lat.dx[k]), int(lat.cost[k])
        graph.add_weighted_edges_from(((sb, j - dy, i - dx), (e, j, i), c) for j, i in zip(jj.tolist(), ii.tolist()))
    return graph


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/bench_planner")
    p.add_argument("--size", type=float, default=10.0)
    p.add_argument("--resolution", type=float, default=0.05)
    p.add_argument("--headings", type=int, default=16)
    p.add_argument("--obstacles", type=int, default=40)
    p.add_argument("--queries", type=int, default=5)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--skip-networkx", action="store_true", help="networkx needs ~2 GB and a minute to build")
    p.add_argument("--methods", default="frontier,wavefront", help="searches to time besides the default")
    args = p.parse_args(argv)

    import dataclasses

    import jax
    import networkx as nx

    from pushjax.planning import frontier
    from pushjax.planning.planner import planner_from_settings
    from pushjax.settings import Settings

    settings = Settings()
    settings = dataclasses.replace(
        settings, planner=dataclasses.replace(settings.planner, resolution=args.resolution, num_headings=args.headings)
    )
    rng = np.random.default_rng(args.seed)
    grid = random_map(rng, args.size, args.resolution, args.obstacles)
    t0 = time.perf_counter()
    planner = planner_from_settings(settings, grid=grid)
    prep_s = time.perf_counter() - t0
    lat = planner.lattice
    unit = lat.unit  # m per integer cost unit
    # the heuristic table alone, built afresh (construction above also built it, inside prep_s)
    radius = frontier.goal_radius_cells(settings.planner.goal_tolerance / args.resolution)
    t0 = time.perf_counter()
    jax.block_until_ready(frontier.build_cost_to_go_table(lat, radius))
    table_s = time.perf_counter() - t0
    print(
        f"device {jax.devices()[0]}; map {grid.shape[1]}x{grid.shape[0]} cells x {args.headings} headings "
        f"= {grid.shape[0] * grid.shape[1] * args.headings} states, {len(lat.cost)} primitives; "
        f"default search {planner.search}; prep (inflate, move costs, heuristic table) {prep_s * 1e3:.0f} ms, "
        f"of which the table (compile + sweeps) {table_s * 1e3:.0f} ms"
    )
    others = {}
    for method in [m for m in args.methods.split(",") if m and m != planner.search]:
        others[method] = planner_from_settings(settings, grid=grid, search=method)
    table = np.asarray(planner.table)
    h_, w_ = lat.shape

    free = np.argwhere(~planner.blocked)
    queries = []
    tries = 0
    while len(queries) < args.queries and tries < 200:
        tries += 1
        b, j, i = free[rng.integers(len(free))]
        gj, gi = free[rng.integers(len(free))][1:]
        start = ((i + 0.5) * args.resolution, (j + 0.5) * args.resolution, b * 2 * math.pi / args.headings)
        goal = ((gi + 0.5) * args.resolution, (gj + 0.5) * args.resolution)
        if math.dist(start[:2], goal) < 0.5 * args.size:
            continue
        t = time.perf_counter()
        res = planner.plan(start, goal)
        if res.found:
            queries.append((start, goal, (int(b), int(j), int(i)), time.perf_counter() - t))
    compile_s = queries[0][3] if queries else float("nan")
    compile_other = {}
    for method, other in others.items():
        t = time.perf_counter()
        other.plan(queries[0][0], queries[0][1])
        compile_other[method] = time.perf_counter() - t

    graph = None
    graph_s = None
    if not args.skip_networkx:
        t = time.perf_counter()
        graph = build_graph(lat, planner.costs)
        graph_s = time.perf_counter() - t
        print(
            f"networkx graph: {graph.number_of_nodes()} nodes, {graph.number_of_edges()} edges, "
            f"built in {graph_s:.1f} s"
        )

    rows = []
    for q, (start, goal, s_state, _) in enumerate(queries):
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            res = planner.plan(start, goal)
            times.append(time.perf_counter() - t)
        mask, goal_c = planner.goal_cells(goal)
        heur = lat.heuristic(goal_c, settings.planner.goal_tolerance / args.resolution)
        # the compiled query alone: packed query in, packed answer back on the host
        (cj, ci), win = planner.goal_window(goal)
        qv = np.concatenate([list(s_state), [cj, ci], win.ravel()]).astype(np.int32)
        query = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            answer = np.asarray(planner._query(planner._query_costs, planner.table, qv))
            query.append(time.perf_counter() - t)
        t = time.perf_counter()
        hq = heapq_astar(lat, planner.costs, s_state, mask, heur)
        hq_s = time.perf_counter() - t

        def h_table(b, j, i, cj=cj, ci=ci):
            return int(table[b, j - cj + h_ - 1, i - ci + w_ - 1])

        t = time.perf_counter()
        hq_t = heapq_astar(lat, planner.costs, s_state, mask, h_table)
        hq_t_s = time.perf_counter() - t
        row = {
            "query": q,
            "start": list(start),
            "goal": list(goal),
            "cost_m": res.cost,
            "iterations": res.iterations,
            "expansions": int(answer[4]),
            "jax_plan_ms": 1e3 * statistics.median(times),
            "jax_query_ms": 1e3 * statistics.median(query),
            "heapq_ms": 1e3 * hq_s,
            "heapq_cost_m": None if hq is None else hq * unit,
            "heapq_table_ms": 1e3 * hq_t_s,
            "heapq_table_cost_m": None if hq_t is None else hq_t * unit,
        }
        for method, other in others.items():
            ts = []
            for _ in range(args.repeats):
                t = time.perf_counter()
                r_other = other.plan(start, goal)
                ts.append(time.perf_counter() - t)
            row[f"plan_ms_{method}"] = 1e3 * statistics.median(ts)
            row[f"cost_m_{method}"] = r_other.cost
        if graph is not None:
            goal_nodes = [(b, j, i) for j, i in np.argwhere(mask) for b in range(args.headings)]
            graph.add_weighted_edges_from((n_, "goal", 0) for n_ in goal_nodes if n_ in graph)

            def h_fn(u, v, heur=heur):
                return 0 if u == "goal" else int(heur[u[1], u[2]])

            t = time.perf_counter()
            c = nx.astar_path_length(graph, s_state, "goal", heuristic=h_fn, weight="weight")
            row["networkx_ms"] = 1e3 * (time.perf_counter() - t)
            row["networkx_cost_m"] = c * unit
            graph.remove_node("goal")
        for key in ["heapq_cost_m", "heapq_table_cost_m", "networkx_cost_m"] + [f"cost_m_{m}" for m in others]:
            if key in row and row[key] is not None and abs(row[key] - res.cost) > 1e-6:
                raise SystemExit(f"cost mismatch on query {q}: jax {res.cost} vs {key} {row[key]}")
        rows.append(row)

    extra = [f"plan_ms_{m}" for m in others]
    cols = ["jax_plan_ms", "jax_query_ms", "heapq_ms", "networkx_ms", "heapq_table_ms"] + extra
    print(f"{'query':>5} {'cost m':>8} {'iters':>5} {'expanded':>8} " + " ".join(f"{c:>14}" for c in cols))
    for r in rows:
        print(
            f"{r['query']:>5} {r['cost_m']:>8.3f} {r['iterations']:>5} {r['expansions']:>8} "
            + " ".join(f"{r.get(c, float('nan')):>14.1f}" for c in cols)
        )
    med = {k: statistics.median(r[k] for r in rows) for k in cols if all(k in r for r in rows)}
    print("median: " + ", ".join(f"{k} {v:.1f}" for k, v in med.items()))
    summary = {
        "device": str(jax.devices()[0]),
        "platform": platform.platform(),
        "processor": platform.processor(),
        "map_cells": list(grid.shape),
        "headings": args.headings,
        "resolution_m": args.resolution,
        "primitives": len(lat.cost),
        "obstacles": args.obstacles,
        "seed": args.seed,
        "search": planner.search,
        "prep_ms": 1e3 * prep_s,
        "heuristic_table_ms": 1e3 * table_s,
        "first_plan_with_compile_s": compile_s,
        "first_plan_with_compile_s_other": compile_other,
        "networkx_graph_build_s": graph_s,
        "median": med,
        "queries": rows,
    }
    _common.write_json(args.out, "bench_planner", summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
