"""Scene geometry: anchors, tags, blocking surfaces, tunnel centreline, and the scene's motions.

Everything that can block a radio path is a vertical surface: a segment in the xy plane extruded
over a height interval (walls span all heights; obstacles stand on the floor). The line of sight
of a tag-anchor pair is blocked when the straight segment between them crosses one of them, a
test done exactly and vectorized over all pairs (`Blockers.blocked`).

Three scene kinds (``geometry.kind`` in conf/scene/*.yaml):
- ``room``: anchors given in W, box obstacles, a planar trolley in a box (indoor);
- ``field``: anchors given in W, a flight that starts far outside their hull and flies in
  (outdoor);
- ``tunnel``: a centreline of straight and circular pieces, walls on both sides, anchors along
  the walls at about one height, obstacles placed in tunnel coordinates, flights along the tunnel.

A ``room`` or ``field`` scene may leave ``geometry.anchors`` empty and draw the anchors of each
flight instead (the ``layouts`` block, `nrio.sim.layouts`).

Motions (``trajectory.kind``): ``planar`` (a trolley at a constant height), ``approach`` and
``tunnel`` (multirotor flights), ``ground`` (a vehicle driving over gently rolling terrain
between random goals in a box, keeping ``clearance`` from the obstacles).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from nrio.sim.layouts import distance_to_polygons
from nrio.sim.trajectory import (
    Motion,
    MotionLimits,
    Terrain,
    make_ground_motion,
    make_motion,
    random_goals_in_box,
)

BLOCKER_KINDS = ("wall", "obstacle")


# ----------------------------------------------------------------------------- centreline
class Centreline:
    """A planar curve of straight and circular pieces, parameterized by arc length s.

    Tunnel coordinates: s along the curve, n to its left (metres); z is unchanged.

    Args:
        pieces: (length, radius) in order; radius > 0 turns left, < 0 right, None is straight.
        start: xy of s = 0.
        heading: direction at s = 0 (radians from the x axis of W).
    """

    def __init__(self, pieces, start=(0.0, 0.0), heading: float = 0.0):
        self.lengths = np.array([float(p[0]) for p in pieces])
        self.curvature = np.array([0.0 if p[1] is None else 1.0 / float(p[1]) for p in pieces])
        self.s0 = np.concatenate([[0.0], np.cumsum(self.lengths)[:-1]])
        self.length = float(self.lengths.sum())
        n = len(pieces)
        self.p0 = np.zeros((n, 2))
        self.theta0 = np.zeros(n)
        p, th = np.asarray(start, float), float(heading)
        for i in range(n):
            self.p0[i], self.theta0[i] = p, th
            p = self._piece_point(i, np.array([self.lengths[i]]))[0]
            th = th + self.curvature[i] * self.lengths[i]

    def _piece_point(self, i, ds: np.ndarray) -> np.ndarray:
        k, th, p = self.curvature[i], self.theta0[i], self.p0[i]
        if k == 0.0:
            return p + ds[:, None] * np.array([np.cos(th), np.sin(th)])
        a = th + k * ds
        return p + np.stack([np.sin(a) - np.sin(th), np.cos(th) - np.cos(a)], axis=1) / k

    def frame(self, s) -> tuple[np.ndarray, np.ndarray]:
        """Points [N, 2] and left normals [N, 2] at arc lengths ``s`` (clamped to the curve)."""
        s = np.clip(np.atleast_1d(np.asarray(s, float)), 0.0, self.length)
        i = np.clip(np.searchsorted(self.s0, s, side="right") - 1, 0, len(self.lengths) - 1)
        ds = s - self.s0[i]
        th = self.theta0[i] + self.curvature[i] * ds
        straight = self.p0[i] + ds[:, None] * np.stack(
            [np.cos(self.theta0[i]), np.sin(self.theta0[i])], axis=1
        )
        k = np.where(self.curvature[i] == 0.0, 1.0, self.curvature[i])
        arc = (
            self.p0[i]
            + np.stack(
                [np.sin(th) - np.sin(self.theta0[i]), np.cos(self.theta0[i]) - np.cos(th)], axis=1
            )
            / k[:, None]
        )
        pts = np.where((self.curvature[i] == 0.0)[:, None], straight, arc)
        return pts, np.stack([-np.sin(th), np.cos(th)], axis=1)

    def to_world(self, s, n) -> np.ndarray:
        """xy [N, 2] of tunnel coordinates (s, n)."""
        pts, nrm = self.frame(s)
        return pts + np.atleast_1d(np.asarray(n, float))[:, None] * nrm

    def project(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tunnel coordinates (s [N], n [N]) of points [N, 2]: the nearest point of the curve."""
        xy = np.atleast_2d(np.asarray(xy, float))
        best_d = np.full(len(xy), np.inf)
        best_s = np.zeros(len(xy))
        for i in range(len(self.lengths)):
            k, th, p, L = self.curvature[i], self.theta0[i], self.p0[i], self.lengths[i]
            if k == 0.0:
                u = (xy - p) @ np.array([np.cos(th), np.sin(th)])
            else:
                d = xy - (p + np.array([-np.sin(th), np.cos(th)]) / k)  # from the arc's centre
                phi = np.arctan2(k * d[:, 0], -k * d[:, 1])
                u = ((phi - th + np.pi) % (2 * np.pi) - np.pi) / k
            u = np.clip(u, 0.0, L)
            dist = np.linalg.norm(self._piece_point(i, u) - xy, axis=1)
            better = dist < best_d
            best_d[better], best_s[better] = dist[better], self.s0[i] + u[better]
        pts, nrm = self.frame(best_s)
        return best_s, np.einsum("ni,ni->n", xy - pts, nrm)

    def samples(self, step: float) -> np.ndarray:
        """Arc lengths that trace the curve with chords of at most ``step`` on its arcs."""
        out = []
        for i, (L, k) in enumerate(zip(self.lengths, self.curvature, strict=True)):
            m = 1 if k == 0.0 else int(np.ceil(L / step))
            out.append(self.s0[i] + np.linspace(0.0, L, m + 1)[:-1])
        out.append([self.length])
        return np.concatenate(out)


# ------------------------------------------------------------------------------- blockers
@dataclass
class Blockers:
    """Vertical blocking surfaces: xy segments ``a -> b`` extruded over [z_lo, z_hi].

    Attributes:
        a, b: [S, 2] segment end points in W.
        z_lo, z_hi: [S] height interval (m) of each surface.
        kind: [S] index into ``BLOCKER_KINDS`` (each kind has its own NLOS channel parameters).
    """

    a: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    b: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    z_lo: np.ndarray = field(default_factory=lambda: np.zeros(0))
    z_hi: np.ndarray = field(default_factory=lambda: np.zeros(0))
    kind: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def add_polyline(
        self, pts: np.ndarray, kind: str, z_lo=-np.inf, z_hi=np.inf, closed: bool = False
    ) -> None:
        """Add the edges of a polyline (a closed one for an obstacle's footprint)."""
        pts = np.asarray(pts, float)
        nxt = np.roll(pts, -1, axis=0) if closed else pts[1:]
        cur = pts if closed else pts[:-1]
        n = len(cur)
        self.a = np.concatenate([self.a, cur])
        self.b = np.concatenate([self.b, nxt])
        self.z_lo = np.concatenate([self.z_lo, np.full(n, float(z_lo))])
        self.z_hi = np.concatenate([self.z_hi, np.full(n, float(z_hi))])
        self.kind = np.concatenate([self.kind, np.full(n, BLOCKER_KINDS.index(kind))])

    def __len__(self) -> int:
        return len(self.a)

    def blocked(self, p: np.ndarray, q: np.ndarray, chunk: int = 1 << 22) -> np.ndarray:
        """Which kinds of surface block each segment p -> q.

        Args:
            p, q: [N, 3] segment end points in W (tags and anchors).
            chunk: segment-surface tests per batch (bounds the memory used).

        Returns:
            [N, len(BLOCKER_KINDS)] bool: True where the segment crosses a surface of that kind.
        """
        N = len(p)
        out = np.zeros((N, len(BLOCKER_KINDS)), dtype=bool)
        if N == 0 or len(self) == 0:
            return out
        e = self.b - self.a  # [S, 2]
        step = max(1, chunk // len(self))
        for s in range(0, N, step):
            P, Q = p[s : s + step], q[s : s + step]
            r = (Q - P)[:, None, :2]  # [n, 1, 2]
            w = self.a[None] - P[:, None, :2]  # [n, S, 2]
            den = r[..., 0] * e[None, :, 1] - r[..., 1] * e[None, :, 0]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = (w[..., 0] * e[None, :, 1] - w[..., 1] * e[None, :, 0]) / den  # along p->q
                v = (w[..., 0] * r[..., 1] - w[..., 1] * r[..., 0]) / den  # along the surface
                z = P[:, None, 2] + u * (Q - P)[:, None, 2]
            hit = (den != 0) & (u > 1e-9) & (u < 1 - 1e-9) & (v >= 0) & (v <= 1)
            hit &= (z >= self.z_lo) & (z <= self.z_hi)
            for k in range(len(BLOCKER_KINDS)):
                sel = self.kind == k
                if sel.any():
                    out[s : s + step, k] = hit[:, sel].any(axis=1)
        return out


def box_polygon(center, size, yaw: float = 0.0) -> np.ndarray:
    """Corners [4, 2] of a rectangle of ``size`` (dx, dy) centred at ``center``, rotated by yaw."""
    hx, hy = 0.5 * np.asarray(size, float)
    c, s = np.cos(yaw), np.sin(yaw)
    corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    return corners @ np.array([[c, s], [-s, c]]) + np.asarray(center, float)


def inside_hull(p_xy: np.ndarray, anchors_xy: np.ndarray, in_range: np.ndarray) -> np.ndarray:
    """Whether each point lies in the xy convex hull of the anchors in range of it.

    Args:
        p_xy: [T, 2] points.
        anchors_xy: [A, 2].
        in_range: [T, A] bool, the anchors that count for each point.
    """
    out = np.zeros(len(p_xy), dtype=bool)
    sets, inverse = np.unique(in_range, axis=0, return_inverse=True)
    for u, members in enumerate(sets):  # the in-range set changes rarely: one hull per set
        if members.sum() < 3:
            continue
        try:
            eq = ConvexHull(anchors_xy[members]).equations  # [F, 3], inside: n.x + c <= 0
        except QhullError:  # collinear anchors span no area
            continue
        rows = np.flatnonzero(inverse.reshape(-1) == u)
        out[rows] = (p_xy[rows] @ eq[:, :2].T + eq[:, 2] <= 1e-9).all(axis=1)
    return out


# ---------------------------------------------------------------------------------- scene
@dataclass
class Scene:
    """A scene instance: what the simulator needs to produce sequences.

    Attributes:
        name: scene name.
        anchor_ids, tag_ids: ids written to anchors.csv / tags.csv.
        anchors_w: [A, 3] true anchor positions (generate the ranges).
        anchors_surveyed_w: [A, 3] the positions given to estimators (true + survey error).
        tags_b: [M, 3] lever arms in B.
        blockers: surfaces that block the line of sight.
        planar, height: the body moves at a constant height (trolley).
        body_side: ``below`` / ``above`` the anchors' plane, or None (`Meta.body_side`).
        trajectory: the ``trajectory`` config block (see `Scene.make_motion`).
        centreline: the tunnel's centreline (tunnel scenes only).
        walls: polylines [K, 2] for plots; obstacles: (footprint [4, 2], height) for plots.
        terrain: the ground of ``ground`` motions (None for the other kinds).
    """

    name: str
    anchor_ids: list[str]
    anchors_w: np.ndarray
    anchors_surveyed_w: np.ndarray
    tag_ids: list[str]
    tags_b: np.ndarray
    blockers: Blockers
    planar: bool
    height: float | None
    trajectory: dict
    body_side: str | None = None
    centreline: Centreline | None = None
    walls: list[np.ndarray] = field(default_factory=list)
    obstacles: list[tuple[np.ndarray, float]] = field(default_factory=list)
    terrain: Terrain | None = None

    @property
    def num_anchors(self) -> int:
        return len(self.anchor_ids)

    def make_motion(self, rng: np.random.Generator, duration: float) -> Motion:
        """A random motion of ``duration`` seconds for this scene (``trajectory.kind``)."""
        cfg = self.trajectory
        limits = MotionLimits(
            max_speed=cfg["max_speed"],
            max_accel=cfg["max_accel"],
            knot_spacing=cfg["knot_spacing"],
            yaw_mode=cfg["yaw"]["mode"],
            max_yaw_rate=cfg["yaw"]["max_rate"],
            max_yaw_accel=cfg["yaw"].get("max_accel", 1.0),
            rest=cfg["rest"],
        )
        speed = tuple(cfg["speed"])
        kind = cfg["kind"]
        if kind == "planar":
            low, high = np.array(cfg["region"]["low"]), np.array(cfg["region"]["high"])
            start, goals = rng.uniform(low, high), random_goals_in_box(low, high, speed, rng)
        elif kind == "approach":
            start, goals = _approach_goals(cfg, speed, rng)
        elif kind == "tunnel":
            if self.centreline is None:
                raise ValueError("trajectory kind 'tunnel' needs a tunnel geometry")
            start, goals = _tunnel_goals(cfg, speed, self.centreline, rng)
        elif kind == "ground":
            polys = [poly for poly, _height in self.obstacles]
            start, goals = _clear_goals(cfg, speed, polys, rng)
            return make_ground_motion(
                start,
                goals,
                duration,
                limits,
                self.terrain if self.terrain is not None else Terrain.flat(),
                height=cfg["height"],
                reach=cfg["reach"],
            )
        else:
            raise ValueError(f"unknown trajectory kind {kind!r} (planar, approach, tunnel, ground)")
        return make_motion(
            start,
            goals,
            duration,
            limits,
            rng,
            planar=self.planar,
            reach=cfg["reach"],
            height=self.height,
        )


def _approach_goals(cfg: dict, speed, rng):
    """Start far out along +x or -x of the anchors and fly in, then roam inside the hull."""
    inside_low, inside_high = np.array(cfg["inside"]["low"]), np.array(cfg["inside"]["high"])
    sign = rng.choice([-1.0, 1.0])
    x0 = sign * rng.uniform(*cfg["start_distance"])
    alt, lat = cfg["altitude"], cfg["lateral"]
    start = np.array([x0, rng.uniform(-lat, lat), rng.uniform(*alt)])
    legs = max(1, int(np.ceil((abs(x0) - inside_high[0]) / cfg["leg"])))
    xs = np.linspace(x0, sign * inside_high[0] * 0.5, legs + 1)[1:]

    def goals():
        for x in xs:
            yield np.array([x, rng.uniform(-lat, lat), rng.uniform(*alt)]), rng.uniform(*speed)
        yield from random_goals_in_box(inside_low, inside_high, speed, rng)

    return start, goals()


GOAL_TRIES = 10_000  # draws per goal before the free space is declared too small


def _clear_goals(cfg: dict, speed, polys: list[np.ndarray], rng):
    """Start and goals in the box ``region`` whose straight connections keep ``clearance`` (m)
    from every obstacle footprint (checked every 0.2 m along them)."""
    low, high = np.array(cfg["region"]["low"], float), np.array(cfg["region"]["high"], float)
    clearance = float(cfg.get("clearance", 0.0))

    def clear(pts: np.ndarray) -> bool:
        return not polys or bool((distance_to_polygons(pts, polys) >= clearance).all())

    def draw(prev: np.ndarray | None) -> np.ndarray:
        for _ in range(GOAL_TRIES):
            g = rng.uniform(low, high)
            if prev is None:
                path = g[None]
            else:
                n = max(2, int(np.ceil(np.linalg.norm(g - prev) / 0.2)) + 1)
                path = prev + np.linspace(0.0, 1.0, n)[:, None] * (g - prev)
            if clear(path):
                return g
        raise ValueError(
            f"no goal clear of the obstacles by {clearance} m in {GOAL_TRIES} draws: "
            "lower trajectory.clearance or widen trajectory.region"
        )

    start = draw(None)

    def goals():
        prev = start
        while True:
            prev = draw(prev)
            yield prev, float(rng.uniform(*speed))

    return start, goals()


def _tunnel_goals(cfg: dict, speed, cl: Centreline, rng):
    """Fly along the tunnel in one direction, turning back near its ends."""
    margin, lat, alt = cfg["end_margin"], cfg["lateral"], cfg["altitude"]
    s = rng.uniform(margin, cl.length - margin)
    direction = rng.choice([-1.0, 1.0])
    start = np.concatenate([cl.to_world(s, rng.uniform(-lat, lat))[0], [rng.uniform(*alt)]])

    def goals():
        nonlocal s, direction
        while True:
            nxt = s + direction * cfg["leg"] * rng.uniform(0.7, 1.3)
            if not margin <= nxt <= cl.length - margin:
                direction = -direction
                nxt = float(np.clip(s + direction * cfg["leg"], margin, cl.length - margin))
            s = nxt
            xy = cl.to_world(s, rng.uniform(-lat, lat))[0]
            yield np.concatenate([xy, [rng.uniform(*alt)]]), rng.uniform(*speed)

    return start, goals()


def build_scene(cfg: dict, rng: np.random.Generator) -> Scene:
    """Build a scene from its config (a plain dict of conf/scene/<name>.yaml).

    Args:
        cfg: the scene config.
        rng: draws the installation: anchor height jitter, survey errors and (``ground``
            motions) the terrain.
    """
    geo = cfg["geometry"]
    kind = geo["kind"]
    blockers = Blockers()
    walls: list[np.ndarray] = []
    obstacles: list[tuple[np.ndarray, float]] = []
    centreline = None
    if kind in ("room", "field"):
        anchors = np.array(geo["anchors"], dtype=float).reshape(-1, 3)
        for ob in geo.get("obstacles") or []:
            poly = box_polygon(ob["center"], ob["size"], np.radians(ob.get("yaw_deg", 0.0)))
            blockers.add_polyline(poly, ob.get("kind", "obstacle"), 0.0, ob["height"], closed=True)
            obstacles.append((poly, float(ob["height"])))
    elif kind == "tunnel":
        pieces = [(p["length"], p["radius"]) for p in geo["pieces"]]
        centreline = Centreline(pieces)
        half = 0.5 * geo["width"]
        s_wall = centreline.samples(geo["wall_step"])
        for side in (1.0, -1.0):
            pts = centreline.to_world(s_wall, np.full(len(s_wall), side * half))
            blockers.add_polyline(pts, "wall")
            walls.append(pts)
        for ob in geo.get("obstacles") or []:
            ds, dn = 0.5 * ob["length"], 0.5 * ob["width"]
            poly = centreline.to_world(
                np.array([ob["s"] - ds, ob["s"] + ds, ob["s"] + ds, ob["s"] - ds]),
                np.array([ob["n"] - dn, ob["n"] - dn, ob["n"] + dn, ob["n"] + dn]),
            )
            blockers.add_polyline(poly, "obstacle", 0.0, ob["height"], closed=True)
            obstacles.append((poly, float(ob["height"])))
        anchors = _tunnel_anchors(geo["anchors"], centreline, half, rng)
    else:
        raise ValueError(f"unknown geometry kind {kind!r} (room, field, tunnel)")
    survey = float(geo.get("anchor_survey_sigma", 0.0))
    surveyed = anchors + rng.normal(0.0, 1.0, anchors.shape) * survey
    tags = np.array(cfg["tags"], dtype=float).reshape(-1, 3)
    traj = cfg["trajectory"]
    planar = traj["kind"] == "planar"
    terrain = None
    if traj["kind"] == "ground":
        ground = traj.get("terrain") or {}
        terrain = Terrain.random(
            float(ground.get("std", 0.0)),
            tuple(ground.get("wavelength", (5.0, 15.0))),
            int(ground.get("waves", 0)),
            rng,
        )
    return Scene(
        name=cfg["name"],
        anchor_ids=[f"a{j:02d}" for j in range(len(anchors))],
        anchors_w=anchors,
        anchors_surveyed_w=surveyed,
        tag_ids=[f"t{i}" for i in range(len(tags))],
        tags_b=tags,
        blockers=blockers,
        planar=planar,
        height=float(traj["height"]) if planar else None,
        trajectory=traj,
        body_side=cfg.get("body_side"),
        centreline=centreline,
        walls=walls,
        obstacles=obstacles,
        terrain=terrain,
    )


def _tunnel_anchors(cfg: dict, cl: Centreline, half_width: float, rng) -> np.ndarray:
    """Anchors along both walls, the right wall staggered by half a spacing, sorted along s."""
    k = np.arange(cfg["per_wall"])
    s_left = cfg["first"] + k * cfg["spacing"]
    s = np.concatenate([s_left, s_left + 0.5 * cfg["spacing"]])
    n = np.concatenate(
        [np.full(len(k), half_width - cfg["inset"]), np.full(len(k), -(half_width - cfg["inset"]))]
    )
    if s.max() > cl.length:
        raise ValueError(
            f"tunnel anchors reach s = {s.max():.1f} m beyond the tunnel's "
            f"{cl.length:.1f} m: reduce anchors.per_wall or anchors.spacing"
        )
    order = np.argsort(s, kind="stable")
    s, n = s[order], n[order]
    z = cfg["height"] + rng.normal(0.0, 1.0, len(s)) * cfg["height_jitter"]
    return np.concatenate([cl.to_world(s, n), z[:, None]], axis=1)
