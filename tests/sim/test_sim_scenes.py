import numpy as np
import pytest
from matplotlib.path import Path as MplPath

from nrio.sim.generate import load_scene_config
from nrio.sim.scenes import Blockers, Centreline, build_scene, inside_hull


@pytest.fixture(scope="module")
def tunnel():
    return build_scene(load_scene_config("tunnel"), np.random.default_rng(0))


def test_centreline_geometry_and_round_trip():
    cl = Centreline([(10.0, None), (np.pi * 5, 10.0), (10.0, None)])  # a 90 degree left turn
    assert cl.length == pytest.approx(20 + np.pi * 5)
    end, normal = cl.frame([cl.length])
    np.testing.assert_allclose(end[0], [20.0, 20.0], atol=1e-12)
    np.testing.assert_allclose(normal[0], [-1.0, 0.0], atol=1e-12)  # heading +y, left is -x
    rng = np.random.default_rng(0)
    s, n = rng.uniform(0, cl.length, 500), rng.uniform(-3, 3, 500)
    s2, n2 = cl.project(cl.to_world(s, n))
    np.testing.assert_allclose(s2, s, atol=1e-9)
    np.testing.assert_allclose(n2, n, atol=1e-9)


def test_blockers_segment_crossings_with_heights():
    b = Blockers()
    b.add_polyline(np.array([[0.0, -1.0], [0.0, 1.0]]), "wall")
    b.add_polyline(np.array([[5, -1], [6, -1], [6, 1], [5, 1]]), "obstacle", 0.0, 2.0, closed=True)
    p = np.array([[-1, 0, 1], [-1, 2, 1], [4, 0, 1], [4, 0, 3], [4, 0, 1], [1, 0, 1]], float)
    q = np.array([[1, 0, 1], [1, 2, 1], [7, 0, 1], [7, 0, 3], [7, 0, 5], [4, 0, 1]], float)
    out = b.blocked(p, q)
    # Through the wall; past its end; through the box; over it; rising over it (z = 2.33 m
    # above the 2 m top at its near side x = 5); short of everything.
    np.testing.assert_array_equal(out, [[1, 0], [0, 0], [0, 1], [0, 0], [0, 0], [0, 0]])
    assert b.blocked(p[:0], q[:0]).shape == (0, 2)


def test_inside_hull_of_the_anchors_in_range():
    a = np.array([[0, 0], [10, 0], [10, 4], [0, 4], [50, 50]], float)
    p = np.array([[5, 2], [-1, 2], [5, 2], [20, 20]], float)
    in_range = np.array([[1, 1, 1, 1, 0], [1, 1, 1, 1, 1], [1, 1, 0, 0, 0], [1, 1, 1, 1, 1]], bool)
    np.testing.assert_array_equal(inside_hull(p, a, in_range), [True, False, False, True])


def test_tunnel_layout_matches_the_paper(tunnel):
    cl = tunnel.centreline
    assert cl.length == pytest.approx(330.0)
    ext = np.ptp(np.concatenate(tunnel.walls), axis=0)
    assert 280 < ext[0] < 340 and 50 < ext[1] < 80  # ~330 m x 60 m
    assert tunnel.num_anchors == 36 and len(tunnel.tag_ids) == 4
    z = tunnel.anchors_w[:, 2]
    assert np.ptp(z) < 0.6 and abs(z.mean() - 2.2) < 0.1  # about one height
    s, n = cl.project(tunnel.anchors_w[:, :2])
    np.testing.assert_allclose(np.abs(n), 5.0 - 0.15, atol=1e-6)  # on the walls
    assert (np.diff(s) > 0).all()  # ids ordered along the tunnel
    survey = np.linalg.norm(tunnel.anchors_surveyed_w - tunnel.anchors_w, axis=1)
    assert 0.01 < survey.mean() < 0.15


def test_tunnel_bend_hides_inner_wall_anchors(tunnel):
    cl = tunnel.centreline
    # On the first (left) bend, from the centreline at its start: an anchor on the inner
    # (left) wall 35 m further is behind the rock, one on the outer wall is in sight.
    tag = np.concatenate([cl.to_world(50.0, 0.0)[0], [2.0]])
    inner = np.concatenate([cl.to_world(85.0, 4.85)[0], [2.2]])
    outer = np.concatenate([cl.to_world(85.0, -4.85)[0], [2.2]])
    straight = np.concatenate([cl.to_world(15.0, 4.85)[0], [2.2]])
    out = tunnel.blockers.blocked(np.stack([tag] * 3), np.stack([inner, outer, straight]))
    np.testing.assert_array_equal(out[:, 0], [True, False, False])


def test_tunnel_flights_stay_in_the_corridor_clear_of_obstacles(tunnel):
    for seed in range(3):
        m = tunnel.make_motion(np.random.default_rng(seed), 90.0)
        p = m.position(np.linspace(0, 90.0, 4000))
        s, n = tunnel.centreline.project(p[:, :2])
        assert np.abs(n).max() < 5.0 - 1.0
        assert (s > 0).all() and (s < tunnel.centreline.length).all()
        assert p[:, 2].min() > 0.8 and p[:, 2].max() < 3.5
        for poly, height in tunnel.obstacles:
            inside = MplPath(poly).contains_points(p[:, :2], radius=0.5)
            assert not (inside & (p[:, 2] < height + 0.5)).any()
        assert np.ptp(s) > 60  # it travels along the tunnel


def test_outdoor_flight_starts_outside_the_hull_and_flies_in():
    sc = build_scene(load_scene_config("outdoor"), np.random.default_rng(0))
    assert sc.num_anchors == 4 and len(sc.tag_ids) == 4
    for seed in range(4):
        m = sc.make_motion(np.random.default_rng(seed), 60.0)
        p = m.position(np.linspace(0, 60.0, 601))
        inside = inside_hull(p[:, :2], sc.anchors_w[:, :2], np.ones((601, 4), bool))
        assert not inside[0] and inside[-1]
        assert inside.mean() < 0.8 and (~inside).mean() > 0.3
        extent = np.ptp(p[:, :2], axis=0)
        assert 36 < extent[0] < 42 and extent[1] < 4.5  # a 40 m x 4 m flight


def test_indoor_is_the_planar_dataset_geometry():
    sc = build_scene(load_scene_config("indoor"), np.random.default_rng(0))
    assert sc.planar and sc.height == pytest.approx(0.964)
    assert sc.num_anchors == 8 and len(sc.tag_ids) == 3
    span = np.ptp(sc.anchors_w[:, :2], axis=0)
    assert 6.5 < span[0] < 7.5 and 5.5 < span[1] < 6.5
    m = sc.make_motion(np.random.default_rng(0), 60.0)
    p = m.position(np.linspace(0, 60.0, 601))
    assert np.abs(p[:, :2]).max() < 1.6 and np.ptp(p[:, 2]) < 1e-12


def test_unknown_kinds_are_refused():
    cfg = load_scene_config("outdoor", {"geometry": {"kind": "cave"}})
    with pytest.raises(ValueError, match="geometry kind"):
        build_scene(cfg, np.random.default_rng(0))
    cfg = load_scene_config("outdoor", {"trajectory": {"kind": "orbit"}})
    with pytest.raises(ValueError, match="trajectory kind"):
        build_scene(cfg, np.random.default_rng(0)).make_motion(np.random.default_rng(0), 5.0)
    with pytest.raises(FileNotFoundError, match="known"):
        load_scene_config("moon")
