"""The jit lattice search is optimal: its cost equals networkx's shortest path on the same lattice."""

import json
import math

import networkx as nx
import numpy as np
import pytest

from pushjax.cli import main
from pushjax.planning import occupancy
from pushjax.planning.config import PlannerConfig
from pushjax.planning.planner import Planner, resample
from pushjax.planning.primitives import PushGeometry, generate

RES, N, H, W = 0.1, 8, 18, 22
CFG = PlannerConfig(resolution=RES, num_headings=N, primitive_length=0.4, reconfiguration=True, goal_tolerance=0.03)


@pytest.fixture(scope="module")
def prims():
    return generate(CFG, PushGeometry(axle_to_centre=0.428, kappa_max=math.tan(0.3) / 0.2965))


def _graph(planner):
    """networkx lattice with the planner's primitives; edges checked cell by cell (independent of
    the vectorised edge-cost code)."""
    lat, blocked = planner.lattice, planner.blocked
    g = nx.DiGraph()
    for k, p in enumerate(planner.prims.primitives):
        for j in range(H):
            for i in range(W):
                ok = all(
                    0 <= j + dj < H and 0 <= i + di < W and not blocked[b, j + dj, i + di] for b, di, dj in lat.swept[k]
                )
                if ok:
                    g.add_edge((p.start_angle, j, i), (p.end_angle, j + p.dy, i + p.dx), weight=int(lat.cost[k]))
    return g


@pytest.mark.parametrize("seed", range(6))
def test_cost_equals_networkx_on_random_maps(prims, seed):
    rng = np.random.default_rng(seed)
    occ = rng.random((H, W)) < 0.12
    grid = occupancy.from_array(occ, RES)
    planner = Planner(prims, grid, CFG, footprint=None)
    graph = _graph(planner)
    free = np.argwhere(~planner.blocked)
    for _ in range(3):
        b, j, i = free[rng.integers(len(free))]
        gx, gy = (rng.integers(W) + 0.5) * RES, (rng.integers(H) + 0.5) * RES
        start = ((i + 0.5) * RES, (j + 0.5) * RES, b * 2 * math.pi / N)
        result = planner.plan(start, (gx, gy))
        mask, _ = planner.goal_cells((gx, gy))
        for jj, ii in np.argwhere(mask):
            for bb in range(N):
                graph.add_edge((bb, jj, ii), "goal", weight=0)
        try:
            expect = nx.dijkstra_path_length(graph, (b, j, i), "goal") * planner.lattice.unit
        except (nx.NetworkXNoPath, nx.NodeNotFound):
            expect = None
        graph.remove_node("goal")
        if expect is None:
            assert not result.found and result.message.startswith("no path")
        else:
            assert result.found
            assert result.cost == pytest.approx(expect, abs=1e-6)
            # the path read back is consistent with the cost
            total = sum(planner.lattice.cost[k] for k, _ in result.moves) * planner.lattice.unit
            assert total == pytest.approx(result.cost, abs=1e-9)
            assert np.hypot(result.block_path[-1, 0] - gx, result.block_path[-1, 1] - gy) <= 0.03 + 1e-9


def test_unreachable_goal_is_a_clear_no_path(prims):
    occ = np.zeros((H, W), bool)
    occ[:, 10] = True  # a wall across the map
    planner = Planner(prims, occupancy.from_array(occ, RES), CFG, footprint=None)
    result = planner.plan((0.35, 0.85, 0.0), (1.85, 0.85))
    assert not result.found and "no path" in result.message


def test_start_in_the_goal_cell_is_found_with_nothing_to_track(prims, tmp_path, capsys):
    planner = Planner(prims, occupancy.empty((0.0, W * RES, 0.0, H * RES), RES), CFG, footprint=None)
    result = planner.plan((0.55, 0.55, 0.0), (0.56, 0.55))
    assert result.found and not result.moves and result.cost == 0
    assert "already is a goal cell" in result.message and result.block_path.shape == (1, 3)
    # the demo says so instead of failing on a one-point reference, before any simulation
    assert main(["demo", "--goal", "0.01", "0", "--out", str(tmp_path), "--no-animation"]) == 1
    assert "nothing to push" in capsys.readouterr().out and not (tmp_path / "metrics.json").exists()


def test_errors_for_bad_queries(prims):
    occ = np.zeros((H, W), bool)
    occ[5, 5] = True
    planner = Planner(prims, occupancy.from_array(occ, RES), CFG, footprint=None)
    with pytest.raises(ValueError, match="in collision"):
        planner.plan((0.55, 0.55, 0.0), (1.0, 1.0))
    with pytest.raises(ValueError, match="goal .* outside the map"):
        planner.plan((0.25, 0.25, 0.0), (9.0, 1.0))
    with pytest.raises(ValueError, match="start .* outside the map"):
        planner.plan((-1.0, 0.25, 0.0), (1.0, 1.0))


def test_resample_spacing():
    poses = np.array([[0, 0, 0], [1.0, 0, 0], [1.0, 0, 1.5], [1.0, 0.5, 1.5]])
    out = resample(poses, 0.1)
    gaps = np.hypot(*np.diff(out[:, :2], axis=0).T)
    assert gaps.max() <= 0.1 + 1e-12
    assert np.isclose(out[-1], poses[-1]).all() and np.isclose(out[0], poses[0]).all()
    assert np.any(np.isclose(out[:, 2], 1.5)) and np.any(np.isclose(out[:, 2], 0.0))


def test_plan_cli_json_and_plot(tmp_path, capsys):
    occ = np.zeros((80, 100), bool)
    occ[30:50, 45:50] = True  # a wall between start and goal
    yaml_path = occupancy.save_yaml(tmp_path / "map.yaml", occupancy.from_array(occ, 0.05))
    png = tmp_path / "plan.png"
    code = main(
        [
            "plan",
            "--start",
            "0.525",
            "2.025",
            "0",
            "--goal",
            "4.5",
            "2.01",
            "--map",
            str(yaml_path),
            "--json",
            "--plot",
            str(png),
            "--set",
            "planner.num_headings=8",
            "--set",
            "planner.primitive_length=0.6",
            "--set",
            "planner.steer_source=stable",
        ]
    )
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["found"] and png.stat().st_size > 0
    path = np.array(out["block_path"])
    assert np.hypot(*(path[-1, :2] - [4.5, 2.01])) <= 0.03 + 1e-9
    assert path[:, 1].min() < 1.45 or path[:, 1].max() > 2.55  # it went round the wall
    assert np.hypot(*np.diff(path[:, :2], axis=0).T).max() <= 0.05 + 1e-4
    assert len(out["car_path"]) == len(path)


def test_plan_cli_errors(tmp_path, capsys):
    bad = tmp_path / "bad.mprim"
    bad.write_text("resolution_m: 0.05\nnumberofangles: x\n")
    assert main(["plan", "--start", "0", "0", "0", "--goal", "1", "0", "--mprim", str(bad)]) == 2
    assert "numberofangles" in capsys.readouterr().err
    assert main(["plan", "--start", "0", "0", "0", "--goal", "1", "0", "--map", str(tmp_path / "none.yaml")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_stable_cli(capsys):
    assert (
        main(
            [
                "stable",
                "--mu-pusher",
                "0.142",
                "--side",
                "0.1",
                "--axle-to-face",
                "0.36",
                "--wheelbase",
                "0.29",
                "--json",
            ]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert out["c_m"] == pytest.approx(0.0382598, abs=1e-6)
    assert out["ellipsoid"]["r_min_m"] == pytest.approx(2.887, abs=1e-3)
    assert out["stable"]["delta_max_rad"] == pytest.approx(0.0879, abs=1e-4)
    assert main(["stable", "--mu-pusher", "-1"]) == 2
    assert "mu_pusher" in capsys.readouterr().err


def test_heuristic_table_is_a_lower_bound_on_the_map_cost(prims):
    """The free-space cost-to-go table never exceeds the true cost to the goal cells on a map with
    obstacles (networkx Dijkstra on the reversed lattice), for every state; it is exact somewhere."""
    rng = np.random.default_rng(11)
    grid = occupancy.from_array(rng.random((H, W)) < 0.12, RES)
    planner = Planner(prims, grid, CFG, footprint=None)
    graph = _graph(planner).reverse(copy=True)
    goal = ((7 + 0.5) * RES, (9 + 0.5) * RES)
    mask, _ = planner.goal_cells(goal)
    (cj, ci), _ = planner.goal_window(goal)
    for jj, ii in np.argwhere(mask):
        for bb in range(N):
            graph.add_edge("goal", (bb, jj, ii), weight=0)
    dist = nx.single_source_dijkstra_path_length(graph, "goal")
    table = np.asarray(planner.table)
    h = {s: int(table[s[0], s[1] - cj + H - 1, s[2] - ci + W - 1]) for s in dist if s != "goal"}
    assert len(h) > 100
    assert all(h[s] <= dist[s] for s in h)
    # and much tighter than the straight-line bound, which ignores turns
    _, goal_c = planner.goal_cells(goal)
    euclid = planner.lattice.heuristic(goal_c, CFG.goal_tolerance / RES)
    far = [s for s in h if dist[s] > 0]
    ratio_table = np.mean([h[s] / dist[s] for s in far])
    ratio_euclid = np.mean([euclid[s[1], s[2]] / dist[s] for s in far])
    assert ratio_table > ratio_euclid + 0.1


def test_wavefront_and_capacity_fallback_match_the_frontier(prims):
    from pushjax.planning import frontier

    rng = np.random.default_rng(3)
    grid = occupancy.from_array(rng.random((H, W)) < 0.1, RES)
    fast = Planner(prims, grid, CFG, footprint=None, search="frontier")
    wave = Planner(prims, grid, CFG, footprint=None, search="wavefront")
    tiny = Planner(prims, grid, CFG, footprint=None, search="frontier")
    # a frontier too small for any real search: every query falls back to the dense search
    tiny._query = frontier.make_frontier_query(tiny.lattice, tiny.tables, tiny._goal_r, batch=2, capacity=16)
    free = np.argwhere(~fast.blocked)
    found = 0
    for _ in range(4):
        b, j, i = free[rng.integers(len(free))]
        start = ((i + 0.5) * RES, (j + 0.5) * RES, b * 2 * math.pi / N)
        goal = ((rng.integers(W) + 0.5) * RES, (rng.integers(H) + 0.5) * RES)
        a, w, t = fast.plan(start, goal), wave.plan(start, goal), tiny.plan(start, goal)
        assert a.found == w.found == t.found
        if a.found:
            found += 1
            assert a.cost == pytest.approx(w.cost, abs=1e-9) and a.cost == pytest.approx(t.cost, abs=1e-9)
            for r in (w, t):
                assert sum(fast.lattice.cost[k] for k, _ in r.moves) * fast.lattice.unit == pytest.approx(
                    r.cost, abs=1e-9
                )
    assert found >= 2


def test_dear_primitives_keep_exact_costs():
    """A re-approach costing ~1.6 km (reconfig_cost_mult=1000) is more than int32 micrometres hold:
    the unit coarsens, and the plan is found with its cost (it was 'no path')."""
    from pushjax.planning.lattice import INF, primitive_cost_m

    geom = PushGeometry(axle_to_centre=0.428, kappa_max=math.tan(0.3) / 0.2965)
    dear = PlannerConfig(
        resolution=0.1, num_headings=8, primitive_length=0.4, reconfiguration=True, reconfig_cost_mult=1000
    )
    prims = generate(dear, geom)
    planner = Planner(prims, occupancy.empty((0.0, 1.0, 0.0, 2.0), 0.1), dear, footprint=None)
    assert planner.lattice.cost.max() < INF // 1000 and planner.lattice.max_cost_m > 1000.0
    r = planner.plan((0.45, 0.45, 0.0), (0.45, 1.25))
    assert r.found and r.reconfigurations == 1 and r.cost > 1000.0
    exact = sum(primitive_cost_m(prims.primitives[k], dear.rotate_cost_m_per_rad, 8) for k, _ in r.moves)
    assert r.cost == pytest.approx(exact, rel=1e-5)


def test_goals_below_the_origin_and_short_straight_pushes_are_planned(prims):
    """plan_from_origin's map reaches 2 m beyond a goal on any side (it began at -2 m); 3 cells
    straight ahead is no combination of the 4- and 2-cell straights, and the one-cell straight makes it one."""
    from pushjax.planning.planner import extent_around, plan_from_origin
    from pushjax.settings import Settings

    planner = Planner(prims, occupancy.empty((0.0, W * RES, 0.0, H * RES), RES), CFG, footprint=None)
    ahead = planner.plan((0.55, 0.95, 0.0), (0.85, 0.95))
    assert ahead.found and ahead.cost == pytest.approx(0.3, abs=1e-4)
    settings = Settings()
    right = plan_from_origin(settings, (2.5, -2.5))  # was outside the map (y from -2.025 m)
    assert right.found and right.goal_error <= settings.planner.goal_tolerance + 1e-9
    x0, x1, y0, y1 = extent_around((0.0, 0.0), (-1.5, -0.5), 0.05)
    assert x0 <= -3.5 and y0 <= -2.5 and x1 >= 2.0 and y1 >= 2.0
    assert (x0 / 0.05) % 1 == pytest.approx(0.5)  # cells centred on the start
