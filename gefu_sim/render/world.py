"""What stands in the world besides the road: roadside objects, street lamps, tunnels.

Generated once per episode from the road's sampled lanes and a seed, so a seed reproduces
the scenery; the renderers only read it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gefu_sim.render.road_geometry import SampledLane

# kind: (length along road, width, height) ranges in m, albedo range, lateral offset from the road edge
OBJECT_KINDS = {
    "post": ((0.12, 0.12), (0.12, 0.12), (1.0, 1.0), (0.6, 0.8), (0.8, 1.2)),
    "tree": ((1.5, 4.0), (1.5, 4.0), (4.0, 11.0), (0.06, 0.15), (3.0, 14.0)),
    "building": ((8.0, 25.0), (6.0, 15.0), (4.0, 14.0), (0.2, 0.5), (12.0, 35.0)),
}


@dataclass
class Boxes:
    """Axis-aligned-to-heading boxes standing on the ground."""

    centre: np.ndarray  # (N, 2) world m
    heading: np.ndarray  # (N,) rad
    size: np.ndarray  # (N, 3) length, width, height m
    albedo: np.ndarray  # (N,)
    emission: np.ndarray  # (N,) radiance emitted (lamps), added to the reflected light
    base: np.ndarray  # (N,) height of the bottom face above the ground, m

    FIELDS = ("centre", "heading", "size", "albedo", "emission", "base")

    @classmethod
    def empty(cls) -> Boxes:
        return cls(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0))

    @classmethod
    def standing(cls, centre, heading, size, albedo, emission=None, base=None) -> Boxes:
        n = len(centre)
        return cls(np.asarray(centre, float).reshape(n, 2), np.asarray(heading, float).reshape(n),
                   np.asarray(size, float).reshape(n, 3), np.asarray(albedo, float).reshape(n),
                   np.zeros(n) if emission is None else np.broadcast_to(emission, (n,)).astype(float),
                   np.zeros(n) if base is None else np.broadcast_to(base, (n,)).astype(float))

    @classmethod
    def concatenate(cls, parts: list[Boxes]) -> Boxes:
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in cls.FIELDS))


@dataclass
class Tunnel:
    centre: np.ndarray  # (N, 2) centreline samples along the route
    heading: np.ndarray  # (N,)
    half_width_m: float
    height_m: float = 5.5


@dataclass
class WorldContent:
    objects: Boxes = field(default_factory=Boxes.empty)
    lamps: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    tunnels: list[Tunnel] = field(default_factory=list)


def _edge_frame(route: list[SampledLane], side: int):
    """Concatenated outer-edge points and headings of the route's road on one side."""
    pts, heads, dist = [], [], []
    total = 0.0
    for lane in route:
        edge = lane.left if side < 0 else lane.right
        d = np.diff(lane.centre, axis=0)
        h = np.arctan2(d[:, 1], d[:, 0])
        pts.append(edge[:-1])
        heads.append(h)
        dist.append(total + lane.s[:-1])
        total += lane.s[-1]
    return np.concatenate(pts), np.concatenate(heads), np.concatenate(dist)


def generate_world(
    left_route: list[SampledLane],
    right_route: list[SampledLane],
    seed: int,
    density: float = 1.0,
    lamp_spacing_m: float = 0.0,
    tunnels_m: tuple = (),
    tunnel_route: list[SampledLane] | None = None,
    tunnel_half_width_m: float = 6.0,
    lamp_height_m: float = 8.0,
    lamp_radiance: float = 2.0,
) -> WorldContent:
    """Scenery along a route. left_route / right_route: the route's leftmost and rightmost
    lanes (sampled), whose outer edges the objects stand beside."""
    rng = np.random.default_rng(seed)
    centres, heads, sizes, albedos = [], [], [], []
    tunnel_ranges = [(a, a + b) for a, b in tunnels_m]
    for side, route in ((-1, left_route), (1, right_route)):
        edge, heading, dist = _edge_frame(route, side)
        normal = np.stack([-np.sin(heading), np.cos(heading)], axis=1) * side  # outward
        for kind, spacing in (("post", 50.0), ("tree", 18.0 / density), ("building", 90.0 / density)):
            (l0, l1), (w0, w1), (h0, h1), (a0, a1), (o0, o1) = OBJECT_KINDS[kind]
            positions = np.arange(rng.uniform(0, spacing), dist[-1], spacing)
            if kind != "post":
                positions = positions + rng.uniform(-0.4, 0.4, positions.size) * spacing
                positions = positions[rng.random(positions.size) < 0.8]
            positions = positions[[not any(a - 20 <= p <= b + 20 for a, b in tunnel_ranges) for p in positions]]
            idx = np.clip(np.searchsorted(dist, positions), 0, len(dist) - 1)
            n = idx.size
            size = np.stack([rng.uniform(l0, l1, n), rng.uniform(w0, w1, n), rng.uniform(h0, h1, n)], axis=1)
            offset = rng.uniform(o0, o1, n) + size[:, 1] / 2
            centres.append(edge[idx] + normal[idx] * offset[:, None])
            heads.append(heading[idx] + (rng.uniform(-0.3, 0.3, n) if kind == "building" else 0.0))
            sizes.append(size)
            albedos.append(rng.uniform(a0, a1, n))
    objects = Boxes.standing(np.concatenate(centres), np.concatenate(heads), np.concatenate(sizes), np.concatenate(albedos))

    lamps = np.zeros((0, 2))
    if lamp_spacing_m > 0:
        edge, heading, dist = _edge_frame(right_route, 1)
        positions = np.arange(lamp_spacing_m / 2, dist[-1], lamp_spacing_m)
        idx = np.clip(np.searchsorted(dist, positions), 0, len(dist) - 1)
        normal = np.stack([-np.sin(heading[idx]), np.cos(heading[idx])], axis=1)
        lamps = edge[idx] + normal * 1.0
        n = len(lamps)
        poles = Boxes.standing(lamps, heading[idx], np.tile([0.2, 0.2, lamp_height_m], (n, 1)), np.full(n, 0.3))
        # lamp heads: a bright box reaching over the road's edge from the pole's top
        lamp_heads = Boxes.standing(lamps - normal * 1.5, heading[idx], np.tile([0.6, 3.0, 0.25], (n, 1)),
                                    np.full(n, 0.3), emission=lamp_radiance, base=lamp_height_m - 0.25)
        objects = Boxes.concatenate([objects, poles, lamp_heads])

    tunnels = []
    if tunnels_m:
        route = tunnel_route or left_route
        centre = np.concatenate([lane.centre[:-1] for lane in route])
        dist = np.concatenate([np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(lane.centre, axis=0), axis=1))])[:-1]
                               + sum(prev.s[-1] for prev in route[:k]) for k, lane in enumerate(route)])
        d = np.gradient(centre, axis=0)
        heading = np.arctan2(d[:, 1], d[:, 0])
        for start, length in tunnels_m:
            sel = np.flatnonzero((dist >= start) & (dist <= start + length))[::4]
            if sel.size >= 2:
                tunnels.append(Tunnel(centre[sel], heading[sel], tunnel_half_width_m))
    return WorldContent(objects, lamps, tunnels)


def in_tunnel(world: WorldContent, xy: np.ndarray) -> bool:
    """Whether a world point lies inside any tunnel (between its walls, along its length)."""
    for t in world.tunnels:
        d = np.linalg.norm(t.centre - xy, axis=1)
        i = int(np.argmin(d))
        if d[i] <= t.half_width_m and 0 < i < len(t.centre) - 1:
            return True
    return False
