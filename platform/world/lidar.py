"""The paper's ego-centred LiDAR: ``rays`` beams of (distance, relative radial speed).

Frame: ray ``i`` points at world angle ``heading + i * 2 pi / rays``, so ray 0 looks along the ego
heading and indices grow with the world angle, the sense in which ``heading`` increases
(highway-env draws y downwards, so that is clockwise on screen). Stock
``LidarObservation.trace`` uses the same algorithm in the world frame (cell 0 along world +x);
here every angle is taken relative to the heading and wrapped to [-pi, pi) before the stock
binning, which keeps the stock logic for sectors that straddle ray 0 and the backward
direction (+-pi).

Per obstacle (a solid rectangle of ``LENGTH`` x ``WIDTH`` at ``position`` / ``heading``, moving
at ``velocity``), as in stock ``trace``: an obstacle whose centre is farther than ``max_range``
is skipped; the ray through its centre gets ``centre distance - WIDTH / 2``; every ray of the
angular sector spanned by its corners gets the exact ray/rectangle distance; a ray keeps the
smallest distance seen, later obstacles winning ties, with speed
``(velocity - origin_velocity) . ray direction``. Differences from stock, on purpose: rays that
see nothing read ``(max_range, 0)`` (stock fills the speed column with ``max_range`` too), and
values are float64 (stock stores float32, so its exact ties can resolve differently).

``ego_lidar_reference`` is the scalar loop; ``ego_lidar`` computes the same with numpy over
obstacles and rays. Both evaluate every quantity with the same elementwise formulas (no BLAS dot
products or norms, whose rounding differs), so their outputs are bit-identical.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["ego_lidar", "ego_lidar_reference", "ray_directions"]

_PI = math.pi
_TWO_PI = 2 * math.pi

Num = float | np.ndarray
"""A float or an array of floats (the shared formulas are elementwise)."""


# -- shared elementwise formulas (scalars or arrays) ---------------------------------------------


def ray_directions(heading: float, rays: int) -> np.ndarray:
    """Unit vectors of all rays, shape (rays, 2); ray 0 along ``heading``."""
    dir_x, dir_y = _ray_axes(heading, rays)
    return np.stack((dir_x, dir_y), axis=1)


def _ray_axes(heading: float, rays: int) -> tuple[np.ndarray, np.ndarray]:
    angles = heading + np.arange(rays) * (_TWO_PI / rays)
    return np.cos(angles), np.sin(angles)


def _ray_segments(
    ox: float, oy: float, dir_x: np.ndarray, dir_y: np.ndarray, max_range: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per ray: Q - R of the stock segment [R, Q] = [origin, origin + max_range * dir], |Q - R|."""
    rqx = (ox + max_range * dir_x) - ox
    rqy = (oy + max_range * dir_y) - oy
    return rqx, rqy, np.sqrt(rqx * rqx + rqy * rqy)


def _relative_angle(dx: np.ndarray, dy: np.ndarray, heading: float, sector: float) -> np.ndarray:
    """Angle of (dx, dy) from the heading, wrapped to [-pi, pi), plus half a sector (stock)."""
    world = np.arctan2(np.ascontiguousarray(dy), np.ascontiguousarray(dx))
    return ((world - heading + _PI) % _TWO_PI - _PI) + sector / 2


def _angle_to_index(angle: np.ndarray, sector: float, rays: int) -> np.ndarray:
    return np.floor(angle / sector).astype(np.int64) % rays


def _corners(
    x: np.ndarray, y: np.ndarray, length: np.ndarray, width: np.ndarray, heading: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Corners A, B, C, D (stock ``rect_corners`` order): inputs (n,), outputs (n, 4)."""
    c = np.cos(heading)[:, None]
    s = np.sin(heading)[:, None]
    lx = _CORNER_X * (length / 2)[:, None]
    ly = _CORNER_Y * (width / 2)[:, None]
    return c * lx - s * ly + x[:, None], s * lx + c * ly + y[:, None]


_CORNER_X = np.array([-1.0, -1.0, 1.0, 1.0])
_CORNER_Y = np.array([-1.0, 1.0, 1.0, -1.0])


def _rect_frames(ox: float, oy: float, cx: np.ndarray, cy: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per rectangle: unit edges u = AB, v = AD and the projections of A, B, D - origin on them.

    These are the ray-independent parts of stock ``distance_to_rect``; inputs (n, 4).
    """
    ax, ay, bx, by, dx, dy = cx[:, 0], cy[:, 0], cx[:, 1], cy[:, 1], cx[:, 3], cy[:, 3]
    ux, uy = bx - ax, by - ay
    u_norm = np.sqrt(ux * ux + uy * uy)
    vx, vy = dx - ax, dy - ay
    v_norm = np.sqrt(vx * vx + vy * vy)
    with np.errstate(divide="ignore", invalid="ignore"):
        ux, uy, vx, vy = ux / u_norm, uy / u_norm, vx / v_norm, vy / v_norm
    arx, ary = ax - ox, ay - oy
    a_u = arx * ux + ary * uy
    b_u = (bx - ox) * ux + (by - oy) * uy
    a_v = arx * vx + ary * vy
    d_v = (dx - ox) * vx + (dy - oy) * vy
    return ux, uy, vx, vy, a_u, b_u, a_v, d_v


def _interval_distance(min_a: Num, max_a: Num, min_b: Num, max_b: Num) -> np.ndarray:
    """Stock ``utils.interval_distance`` (negative when the intervals overlap)."""
    return np.where(min_a < min_b, min_b - max_a, min_a - max_b)


def _ray_rect_distance(
    rqx: Num,
    rqy: Num,
    rq_norm: Num,
    frame: tuple[Num, ...],
) -> np.ndarray:
    """Stock ``utils.distance_to_rect`` of ray segment (``_ray_segments``) and rectangle frame
    (``_rect_frames``); inf where the ray misses. Elementwise over (ray, rectangle) pairs.
    """
    ux, uy, vx, vy, a_u, b_u, a_v, d_v = frame
    rqu = rqx * ux + rqy * uy
    rqv = rqx * vx + rqy * vy
    with np.errstate(divide="ignore", invalid="ignore"):
        i1a, i1b = a_u / rqu, b_u / rqu
        i2a, i2b = a_v / rqv, d_v / rqv
    forward_u, forward_v = rqu >= 0, rqv >= 0
    lo1, hi1 = np.where(forward_u, i1a, i1b), np.where(forward_u, i1b, i1a)
    lo2, hi2 = np.where(forward_v, i2a, i2b), np.where(forward_v, i2b, i2a)
    hit = (
        (_interval_distance(lo1, hi1, lo2, hi2) <= 0)
        & (_interval_distance(0.0, 1.0, lo1, hi1) <= 0)
        & (_interval_distance(0.0, 1.0, lo2, hi2) <= 0)
    )
    entry = np.where(lo2 > lo1, lo2, lo1)  # Python max(lo1, lo2)
    return np.where(hit, entry * rq_norm, np.inf)


def _radial_speed(vx: Num, vy: Num, ovx: float, ovy: float, dir_x: Num, dir_y: Num) -> Num:
    return (vx - ovx) * dir_x + (vy - ovy) * dir_y


def _solid(obstacles: Sequence) -> list:
    return [o for o in obstacles if getattr(o, "solid", True)]


# -- reference -----------------------------------------------------------------------------------


def ego_lidar_reference(
    origin: np.ndarray,
    heading: float,
    origin_velocity: np.ndarray,
    obstacles: list,
    rays: int = 120,
    max_range: float = 50.0,
) -> np.ndarray:
    """Scalar ego-frame LiDAR mirroring stock ``LidarObservation.trace``; shape (rays, 2).

    ``obstacles`` are road objects other than the observer (non-solid ones are skipped); each
    needs ``position``, ``heading``, ``velocity``, ``LENGTH`` and ``WIDTH``. Angles are
    ``wrap_to_pi(world angle - heading) + sector / 2`` and then binned as stock does.
    """
    sector = _TWO_PI / rays
    grid = np.zeros((rays, 2))
    grid[:, 0] = max_range
    ox, oy = float(origin[0]), float(origin[1])
    ovx, ovy = float(origin_velocity[0]), float(origin_velocity[1])
    dir_x, dir_y = _ray_axes(heading, rays)
    rqx, rqy, rq_norm = _ray_segments(ox, oy, dir_x, dir_y, max_range)
    for obstacle in _solid(obstacles):
        px, py = float(obstacle.position[0]), float(obstacle.position[1])
        dx, dy = px - ox, py - oy
        center_distance = math.sqrt(dx * dx + dy * dy)
        if center_distance > max_range:
            continue
        velocity = obstacle.velocity
        vx, vy = float(velocity[0]), float(velocity[1])
        angle = _relative_angle(np.array([dx]), np.array([dy]), heading, sector)
        center_index = int(_angle_to_index(angle, sector, rays)[0])
        distance = center_distance - obstacle.WIDTH / 2
        if distance <= grid[center_index, 0]:
            speed = _radial_speed(vx, vy, ovx, ovy, dir_x[center_index], dir_y[center_index])
            grid[center_index] = distance, speed

        cx, cy = _corners(
            np.array([px]),
            np.array([py]),
            np.array([float(obstacle.LENGTH)]),
            np.array([float(obstacle.WIDTH)]),
            np.array([float(obstacle.heading)]),
        )
        frame = tuple(float(x[0]) for x in _rect_frames(ox, oy, cx, cy))
        angles = _relative_angle(cx[0] - ox, cy[0] - oy, heading, sector).tolist()
        min_angle, max_angle = min(angles), max(angles)
        if min_angle < -_PI / 2 < _PI / 2 < max_angle:  # the sector wraps around +-pi
            min_angle, max_angle = max_angle, min_angle + _TWO_PI
        start, end = _angle_to_index(np.array([min_angle, max_angle]), sector, rays).tolist()
        if start < end:
            indexes = list(range(start, end + 1))
        else:  # the sector wraps around ray 0
            indexes = list(range(start, rays)) + list(range(0, end + 1))
        for index in indexes:
            distance = float(_ray_rect_distance(rqx[index], rqy[index], rq_norm[index], frame))
            if distance <= grid[index, 0]:
                speed = _radial_speed(vx, vy, ovx, ovy, dir_x[index], dir_y[index])
                grid[index] = distance, speed
    return grid


# -- vectorised ----------------------------------------------------------------------------------


def ego_lidar(
    origin: np.ndarray,
    heading: float,
    origin_velocity: np.ndarray,
    obstacles: list,
    rays: int = 120,
    max_range: float = 50.0,
) -> np.ndarray:
    """Vectorised ``ego_lidar_reference`` (identical values); shape (rays, 2).

    The stock sequential update (``d <= grid`` then overwrite) leaves on each ray the update with
    the smallest distance, the last one among ties; so per ray the winner is the obstacle with the
    smallest distance (ties: highest list position), if that distance is <= max_range.
    """
    sector = _TWO_PI / rays
    grid = np.zeros((rays, 2))
    grid[:, 0] = max_range
    solid = _solid(obstacles)
    if not solid:
        return grid
    ox, oy = float(origin[0]), float(origin[1])
    ovx, ovy = float(origin_velocity[0]), float(origin_velocity[1])
    positions = np.array([o.position for o in solid], dtype=np.float64).reshape(-1, 2)
    dx = positions[:, 0] - ox
    dy = positions[:, 1] - oy
    center_distance = np.sqrt(dx * dx + dy * dy)
    visible = np.flatnonzero(~(center_distance > max_range))
    if not len(visible):
        return grid
    seen = [solid[k] for k in visible.tolist()]
    n = len(seen)
    dx, dy, center_distance = dx[visible], dy[visible], center_distance[visible]
    px, py = positions[visible, 0], positions[visible, 1]
    length = np.array([float(o.LENGTH) for o in seen])
    width = np.array([float(o.WIDTH) for o in seen])
    headings = np.array([float(o.heading) for o in seen])

    dir_x, dir_y = _ray_axes(heading, rays)
    rqx, rqy, rq_norm = _ray_segments(ox, oy, dir_x, dir_y, max_range)
    center_index = _angle_to_index(_relative_angle(dx, dy, heading, sector), sector, rays)
    cx, cy = _corners(px, py, length, width, headings)
    angles = _relative_angle(cx - ox, cy - oy, heading, sector)
    min_angle, max_angle = angles.min(axis=1), angles.max(axis=1)
    wraps = (min_angle < -_PI / 2) & (max_angle > _PI / 2)
    min_angle, max_angle = (
        np.where(wraps, max_angle, min_angle),
        np.where(wraps, min_angle + _TWO_PI, max_angle),
    )
    start = _angle_to_index(min_angle, sector, rays)
    end = _angle_to_index(max_angle, sector, rays)
    # stock sector: start..end, wrapping through ray 0 when start >= end (all rays if equal)
    span = np.where(start == end, rays - 1, (end - start) % rays)
    covered = (np.arange(rays)[None, :] - start[:, None]) % rays <= span[:, None]
    rows, cols = np.nonzero(covered)
    frame = tuple(x[rows] for x in _rect_frames(ox, oy, cx, cy))
    distance = np.full((n, rays), np.inf)
    distance[rows, cols] = _ray_rect_distance(rqx[cols], rqy[cols], rq_norm[cols], frame)
    obstacle = np.arange(n)
    distance[obstacle, center_index] = np.fmin(
        distance[obstacle, center_index], center_distance - width / 2
    )
    distance[np.isnan(distance)] = np.inf  # nan never passes the stock "<=" test
    winner = n - 1 - np.argmin(distance[::-1], axis=0)  # last obstacle among equal minima
    best = distance[winner, np.arange(rays)]
    hit = best <= max_range
    w = winner[hit]
    grid[hit, 0] = best[hit]
    if len(w):  # velocities of the obstacles that won a ray only
        needed = np.unique(w)
        velocity = np.array([seen[k].velocity for k in needed.tolist()], dtype=np.float64)
        rows = np.searchsorted(needed, w)
        vx, vy = velocity[rows, 0], velocity[rows, 1]
        grid[hit, 1] = _radial_speed(vx, vy, ovx, ovy, dir_x[hit], dir_y[hit])
    return grid
