import math

import numpy as np
import pytest

from metricnet_data.sim.navgrid import PathError, build_navgrids, mesh_sections, plan_episode, resample_path
from metricnet_data.sim.render import Renderer
from metricnet_data.sim.scene_mesh import Scene
from metricnet_data.sim.scene_mesh import MeshBuilder
from metricnet_data.sim.procedural import generate_scene
from sim_fixtures import box_room

RADIUS = 0.17


def true_clearance(renderer, x, y, floor_z=0.0, heights=(0.1, 0.3, 0.6, 1.0), n_dirs=180):
    """Independent check: horizontal rays against the real mesh, nearest hit over directions and heights."""
    a = np.arange(n_dirs) * (2 * math.pi / n_dirs)
    d = np.stack([np.cos(a), np.sin(a), np.zeros(n_dirs)], 1)
    best = np.inf
    for h in heights:
        o = np.tile([x, y, floor_z + h], (n_dirs, 1))
        _, dist = renderer.cast(o, d)
        best = min(best, float(dist.min()))
    return best


def test_box_room_grid_and_clearance():
    scene = box_room(3.0, 2.0, 2.5)
    grids = build_navgrids(scene)
    assert len(grids) == 1
    g = grids[0]
    assert g.level_z == pytest.approx(0.0, abs=1e-6)
    assert g.clearance(0.0, 0.0) == pytest.approx(2.0, abs=0.01)
    assert g.clearance(2.5, 1.0) == pytest.approx(0.5, abs=0.01)
    assert g.collides(2.9, 0.0, RADIUS) and not g.collides(2.5, 0.0, RADIUS)
    assert g.collides(10.0, 0.0)  # off the floor
    xy = g.to_world(np.argwhere(g.free))
    lim = RADIUS + g.cfg["margin_m"]
    assert (np.abs(xy[:, 0]) < 3.0 - lim + 1e-9).all() and (np.abs(xy[:, 1]) < 2.0 - lim + 1e-9).all()
    assert g.free_area_m2 == pytest.approx((6 - 2 * lim) * (4 - 2 * lim), rel=0.08)


def _room_with_things() -> Scene:
    b = MeshBuilder()
    room = box_room(4.0, 3.0, 2.5)
    b.add(room.vertices, room.faces, room.face_colors)
    b.box((1.0, 1.0, 0.0), (2.0, 2.0, 0.8), (90, 60, 30))  # a cabinet
    b.box((-2.0, -2.0, 0.7), (-1.0, -1.0, 0.74), (90, 90, 30))  # a table top without legs: blocks from above
    b.box((-2.0, 1.0, 0.0), (-1.0, 2.0, 0.01), (150, 30, 30))  # a rug: walkable
    v, f, c = b.build()
    return Scene(v, f, c)


def test_obstacles_from_sections_columns_and_rugs():
    g = build_navgrids(_room_with_things())[0]
    assert not g.is_free(1.5, 1.5) and g.collides(1.5, 1.5)
    assert g.clearance(1.5, 0.5) == pytest.approx(0.5, abs=0.02)  # to the cabinet side
    assert not g.is_free(-1.5, -1.5)  # under the table top
    assert g.is_free(-1.5, 1.5)  # on the rug
    segs = mesh_sections(box_room(4.0, 3.0, 2.5), 0.5)
    assert len(segs) == 8  # two triangles per wall


def test_planned_poses_are_collision_free_against_the_mesh():
    scene = generate_scene(7)
    r = Renderer(scene, threads=1)
    g = build_navgrids(scene, renderer=r)[0]
    rng = np.random.default_rng(0)
    for spacing in (0.25, 0.10):
        ep = plan_episode(g, rng, spacing)
        assert ep.geodesic_m >= 7.5
        steps = np.linalg.norm(np.diff(ep.position, axis=0), axis=1)
        assert steps.max() <= spacing + 1e-9 and np.median(steps) > 0.9 * spacing
        heading = np.arctan2(np.diff(ep.position[:, 1]), np.diff(ep.position[:, 0]))
        dyaw = np.angle(np.exp(1j * (ep.yaw[:-1] - heading)))
        assert np.abs(dyaw).max() < 0.6
        assert (g.clearance(ep.position[:, 0], ep.position[:, 1]) > RADIUS).all()
        for x, y in ep.position[:: max(1, len(ep.position) // 25)]:
            assert true_clearance(r, x, y) > RADIUS


def test_sample_pair_refuses_impossible_distances():
    g = build_navgrids(box_room(2.0, 2.0, 2.5))[0]
    with pytest.raises(PathError, match="at least"):
        g.sample_pair(np.random.default_rng(0), min_geodesic=7.5, tries=3)


def test_resample_path_spacing():
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    pts = resample_path(path, 0.25)
    assert len(pts) == 9
    np.testing.assert_allclose(pts[4], [1.0, 0.0])
    np.testing.assert_allclose(pts[-1], [1.0, 1.0])


def test_paths_over_a_step_are_rejected():
    g = build_navgrids(box_room(3.0, 2.0, 2.5))[0]
    g.cfg = {**g.cfg, "min_geodesic_m": 5.0}  # every such pair crosses x = 0
    ok = plan_episode(g, np.random.default_rng(0), 0.25, tries=2)
    assert np.ptp(ok.floor_z) <= 0.05
    xs = g.to_world(np.argwhere(np.ones(g.shape, bool)))[:, 0].reshape(g.shape)
    g.floor = np.where(xs > 0, g.floor + 0.1, g.floor)  # a 10 cm step halfway
    with pytest.raises(PathError, match="height range"):
        plan_episode(g, np.random.default_rng(0), 0.25, tries=3)


def test_geodesic_paths_hug_the_clearance_limit_clearance_paths_keep_room():
    """Benchmark episodes: plain geodesic shortest paths for the bare 0.17 m radius; training paths
    keep their clearance preference, an explicit option (nav.path_cost)."""
    from metricnet_data.sim.navgrid import BENCHMARK_NAV, NavGrid

    scene = _room_with_things()
    geo = build_navgrids(scene, dict(BENCHMARK_NAV))[0]
    pref = build_navgrids(scene, {"path_cost": "clearance"})[0]
    start, goal = (0.5, -1.0), (2.5, 2.5)  # around the cabinet at [1, 2] x [1, 2]
    p_geo = geo.shortest_path(start, goal)
    p_pref = pref.smooth_path(pref.shortest_path(start, goal))
    length = lambda p: float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())  # noqa: E731
    c_geo = geo.clearance(p_geo[:, 0], p_geo[:, 1])
    c_pref = pref.clearance(p_pref[:, 0], p_pref[:, 1])
    # the shortest path touches the clearance limit: within one cell (0.05 m) of the robot radius, never below it
    assert RADIUS < c_geo.min() <= RADIUS + 0.05
    assert c_pref.min() > c_geo.min() + 0.05 and length(p_geo) < length(p_pref)
    # the benchmark grid admits every cell with more than the bare radius of clearance, the training grid 0.22 m
    assert geo.free.sum() > pref.free.sum()
    assert isinstance(geo, NavGrid) and geo.cfg["path_cost"] == "geodesic" and geo.cfg["margin_m"] == 0.0
    with pytest.raises(ValueError, match="path_cost"):
        build_navgrids(scene, {"path_cost": "bogus"})[0].shortest_path(start, goal)


def test_benchmark_purpose_plans_geodesic_paths_training_keeps_the_option():
    from metricnet_data.sim.synth import resolve_config

    bench = resolve_config(purpose="benchmark")["nav"]
    assert bench["path_cost"] == "geodesic" and bench["margin_m"] == 0.0 and bench["smoothing_m"] == 0.0
    assert bench["robot_radius_m"] == RADIUS
    train = resolve_config(purpose="policy")["nav"]
    assert train["path_cost"] == "clearance" and train["margin_m"] == 0.05
    assert resolve_config(purpose="policy", overrides={"nav": {"path_cost": "geodesic"}})["nav"]["path_cost"] == \
        "geodesic"
    with pytest.raises(ValueError, match="path_cost"):
        resolve_config(purpose="policy", overrides={"nav": {"path_cost": "shortest"}})


def test_mixed_path_cost_draws_both_kinds_per_path_and_metricnet_data_uses_it():
    """``nav.path_cost: mixed`` (the scalenet purpose's default): each path draws clearance or geodesic from the
    planning rng, so MetricNet sees straight wall-hugging runs and room-keeping curves at every scale."""
    from metricnet_data.sim.synth import resolve_config

    assert resolve_config(purpose="scalenet")["nav"]["path_cost"] == "mixed"
    assert resolve_config(purpose="policy")["nav"]["path_cost"] == "clearance"
    grid = build_navgrids(_room_with_things(), {"path_cost": "mixed", "min_geodesic_m": 2.0, "max_geodesic_m": 6.0})[0]
    kinds = [plan_episode(grid, np.random.default_rng([0, k]), 0.1).path_cost for k in range(12)]
    assert set(kinds) == {"clearance", "geodesic"}
    again = [plan_episode(grid, np.random.default_rng([0, k]), 0.1).path_cost for k in range(12)]
    assert again == kinds  # the same seed, the same draw
    with pytest.raises(ValueError, match="drawn per path"):
        grid.shortest_path((0.5, -1.0), (2.5, 2.5))


def _crafted(v: np.ndarray, f: np.ndarray) -> Scene:
    return Scene(np.asarray(v, float), np.asarray(f, np.int64), np.full((len(f), 3), 128, np.uint8),
                 spec={"kind": "mesh", "path": "/scenes/crafted.glb"}, name="crafted")


@pytest.mark.parametrize("value", [np.nan, np.inf, 1e30, 1e308])
def test_a_mesh_with_hostile_vertices_is_refused_naming_the_file(value):
    room = box_room()
    v = np.concatenate([room.vertices, [[value, 0.0, 0.5], [0.0, 0.1, 0.5], [0.1, 0.0, 0.5]]])
    f = np.concatenate([room.faces, [[len(v) - 3, len(v) - 2, len(v) - 1]]])
    v2 = v.copy()
    v2[-3] = [-value, 0.0, 0.5]
    for verts in (v, np.concatenate([v2, [[value, 0.0, 0.5]]])):  # one far vertex; both signs (the span overflows)
        with pytest.raises(ValueError, match="crafted.glb") as e:
            build_navgrids(_crafted(verts, f))
        assert "NaN or infinite" in str(e.value) or "too large" in str(e.value)
    with pytest.raises(ValueError, match="crafted.glb.*no triangles"):
        build_navgrids(_crafted(np.zeros((0, 3)), np.zeros((0, 3))))


def test_degenerate_triangles_give_a_kd_trees_clearance():
    """Zero-area triangles (collinear, or all three corners at one point) crossing the obstacle band, and a
    sliver inside one grid cell: the grid's clearance is a k-d tree's, bit for bit."""
    from scipy.spatial import cKDTree

    room = box_room(3.0, 2.0, 2.5)
    extra_v = np.array([[0.5, 0.5, 0.0], [0.5, 0.5, 0.4], [0.5, 0.5, 0.8],  # collinear, vertical
                        [-1.0, 0.3, 0.3], [-1.0, 0.3, 0.3], [-1.0, 0.3, 0.3],  # one point
                        [1.0, -1.0, 0.05], [1.01, -1.0, 0.9], [1.0, -1.01, 0.9],  # a sliver in one cell
                        [-2.0, -1.0, 0.2], [-2.0, -1.0, 0.6], [-1.0, -1.0, 0.4]])  # on cell edges
    n = len(room.vertices)
    v = np.concatenate([room.vertices, extra_v])
    f = np.concatenate([room.faces, n + np.arange(12).reshape(4, 3)])
    g = build_navgrids(_crafted(v, f))[0]
    rng = np.random.default_rng(0)
    q = np.concatenate([rng.uniform(-4, 4, (3000, 2)), g.obstacle_points[::7],
                        g.to_world(np.argwhere(np.ones(g.shape, bool)))])
    assert np.array_equal(g.nearest_obstacle(q), cKDTree(g.obstacle_points).query(q)[0])


def test_the_grids_geodesic_search_gives_a_new_searchs_numbers_between_paths_of_every_kind():
    """A grid keeps one search for its geodesic fields; interleaved with paths of both cost kinds (searches that
    stop at their goal), every field and path equals a new search's; the component cells it keeps for start
    draws equal a fresh lookup's, and mesh sections cut with the triangles gathered once equal those cut from the
    scene."""
    from skimage.graph import MCP_Geometric

    scene = generate_scene(4)
    g = build_navgrids(scene)[0]
    assert g._geodesic_search() is g._geodesic_search()
    rng = np.random.default_rng(0)
    cells = np.argwhere(g.components == g.components[tuple(np.argwhere(g.free)[0])])
    for k in range(6):
        s, t = cells[rng.integers(len(cells))], cells[rng.integers(len(cells))]
        fresh = MCP_Geometric(np.where(g.free, 1.0, np.inf), fully_connected=True)
        cum, _ = fresh.find_costs([tuple(s)])
        assert np.array_equal(g.geodesic_from(s), cum * g.cell), k
        kind = ("clearance", "geodesic")[k % 2]
        fresh = MCP_Geometric(g._cost(kind), fully_connected=True)
        fresh.find_costs([tuple(s)], [tuple(t)])
        want = g.to_world(np.array(fresh.traceback(tuple(t))))
        assert np.array_equal(g.shortest_path(g.to_world(s), g.to_world(t), kind), want), k
    ids, share, cells_of = g._component_cells()
    assert g._component_cells()[2] is cells_of and len(ids) == len(cells_of)
    for i in ids:  # the cells a start is drawn from, in the order a fresh np.argwhere gives them
        assert np.array_equal(cells_of[int(i)], np.argwhere(g.components == i))
    assert np.isclose(share.sum(), 1.0)
    tri = scene.vertices[scene.faces]
    for h in (0.2, 0.55, 1.0):
        assert np.array_equal(mesh_sections(scene, h, tri), mesh_sections(scene, h))
