"""Geometry of the simulator in JAX: oriented boxes, polygons as edge lists, paths.

Shapes are per scene unless batched by vmap. Polygons are flat edge lists (starts [E, 2], ends
[E, 2]) with an owner per edge, so that any number of polygons fits one fixed shape.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def box_corners(centre: jax.Array, yaw: jax.Array, length: jax.Array, width: jax.Array):
    """Corners [..., 4, 2] of oriented boxes in nuPlan's order: front-left, rear-left, rear-right,
    front-right."""
    u = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)], -1) * (length / 2)[..., None]
    n = jnp.stack([-jnp.sin(yaw), jnp.cos(yaw)], -1) * (width / 2)[..., None]
    c = centre
    return jnp.stack([c + u + n, c - u + n, c - u - n, c + u - n], axis=-2)


def boxes_overlap(corners_a: jax.Array, corners_b: jax.Array) -> jax.Array:
    """Whether convex quadrilaterals [..., 4, 2] intersect, touching included (shapely's
    `intersects`), by the separating-axis test on both boxes' edge normals. [...] bool."""

    def axes(c):
        e = jnp.roll(c, -1, axis=-2) - c
        return jnp.stack([-e[..., 1], e[..., 0]], -1)  # [..., 4, 2]

    corners_a, corners_b = jnp.broadcast_arrays(corners_a, corners_b)
    ax = jnp.concatenate([axes(corners_a), axes(corners_b)], axis=-2)  # [..., 8, 2]
    pa = jnp.einsum("...kd,...jd->...kj", ax, corners_a)  # [..., 8, 4]
    pb = jnp.einsum("...kd,...jd->...kj", ax, corners_b)
    separated = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return ~separated.any(-1)


def segment_distance(p: jax.Array, a: jax.Array, b: jax.Array) -> jax.Array:
    """Distance [..., E] from points p [..., 2] to segments a, b [E, 2]."""
    ab = b - a
    ap = p[..., None, :] - a
    t = jnp.clip(jnp.sum(ap * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    return jnp.linalg.norm(ap - t[..., None] * ab, axis=-1)


def crossings(p: jax.Array, a: jax.Array, b: jax.Array) -> jax.Array:
    """Whether a ray from p [..., 2] towards +x crosses each edge a -> b [E, 2] (the even-odd rule's
    count, half-open in y so that shared vertices count once). [..., E] bool."""
    px, py = p[..., 0:1], p[..., 1:2]
    ay, by = a[:, 1], b[:, 1]
    straddles = (ay > py) != (by > py)
    x_at = a[:, 0] + (py - ay) * (b[:, 0] - a[:, 0]) / jnp.where(by == ay, 1.0, by - ay)
    return straddles & (px < x_at)


def inside_polygons(
    p: jax.Array, a: jax.Array, b: jax.Array, owner: jax.Array, n: int, strict: bool = True
):
    """Which of n polygons (edges a, b [E, 2], owner [E], -1 = padding) hold each point p [..., 2]:
    strictly (a point on an edge is outside, as shapely's `contains`), or, with `strict=False`, by
    the crossing count alone (edge points either way; half the work). [..., n] bool."""
    cross = crossings(p, a, b) & (owner >= 0)
    counts = jax.ops.segment_sum(
        jnp.moveaxis(cross.astype(jnp.int32), -1, 0), jnp.maximum(owner, 0), num_segments=n
    )
    inside = counts % 2 == 1
    if strict:
        on_edge = segment_distance(p, a, b) <= 1e-9
        touching = jax.ops.segment_max(
            jnp.moveaxis((on_edge & (owner >= 0)).astype(jnp.int32), -1, 0),
            jnp.maximum(owner, 0),
            num_segments=n,
        )
        inside = inside & (touching <= 0)
    return jnp.moveaxis(inside, 0, -1)


def inside_area(p: jax.Array, a: jax.Array, b: jax.Array, ring: jax.Array, even_odd: jax.Array):
    """Whether points p [..., 2] lie strictly inside an area of rings (edges a, b [D, 2], ring id
    [D], -1 = padding): inside an odd number of rings (even-odd rule) or inside any ring (union).
    [...] bool."""
    n = ring.shape[0]
    per_ring = inside_polygons(p, a, b, ring, n)  # [..., D]: a ring per edge slot at most
    count = per_ring.sum(-1)
    return jnp.where(even_odd, count % 2 == 1, count > 0)


def distance_to_edges(p: jax.Array, a: jax.Array, b: jax.Array, valid: jax.Array) -> jax.Array:
    """Distance [...] from points p [..., 2] to the nearest valid edge (inf if none)."""
    return jnp.min(jnp.where(valid, segment_distance(p, a, b), jnp.inf), axis=-1)


def project_on_path(p: jax.Array, path_xy: jax.Array, path_s: jax.Array, valid: jax.Array):
    """Arc length (m) and distance (m) of points p [..., 2] on a polyline of points path_xy [P, 2] with
    arc lengths path_s [P] (valid [P], a prefix): the nearest point on its segments."""
    a, b = path_xy[:-1], path_xy[1:]
    seg_ok = valid[1:]
    ab = b - a
    ap = p[..., None, :] - a
    len2 = jnp.maximum(jnp.sum(ab * ab, -1), 1e-12)
    t = jnp.clip(jnp.sum(ap * ab, -1) / len2, 0.0, 1.0)
    d = jnp.linalg.norm(ap - t[..., None] * ab, axis=-1)
    d = jnp.where(seg_ok, d, jnp.inf)
    k = jnp.argmin(d, axis=-1)
    s = path_s[:-1][k] + jnp.take_along_axis(t, k[..., None], -1)[..., 0] * jnp.sqrt(len2)[k]
    return s, jnp.take_along_axis(d, k[..., None], -1)[..., 0]


def interpolate_path(path: jax.Array, path_s: jax.Array, valid: jax.Array, s: jax.Array):
    """Poses [..., 3] (x, y, heading) at arc lengths s [...] along a path [P, 3] (clamped to its
    valid extent; the heading is the segment's)."""
    n = jnp.maximum(valid.sum(), 1)
    end = path_s[n - 1]
    s = jnp.clip(s, 0.0, end)
    k = jnp.clip(jnp.searchsorted(path_s[:-1], s, side="right") - 1, 0, jnp.maximum(n - 2, 0))
    s0, s1 = path_s[k], path_s[jnp.minimum(k + 1, n - 1)]
    w = jnp.where(s1 > s0, (s - s0) / jnp.where(s1 > s0, s1 - s0, 1.0), 0.0)
    p0, p1 = path[k, :2], path[jnp.minimum(k + 1, n - 1), :2]
    xy = p0 + w[..., None] * (p1 - p0)
    return jnp.concatenate([xy, path[k, 2:3]], axis=-1)
