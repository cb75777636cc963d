"""A drop-in fast Road / RoadNetwork for highway-env, bit-identical to the stock simulator.

Stock highway-env spends most of a dense simulation step in three places: every vehicle scans
every other vehicle through ``lane.local_coordinates`` to find its neighbours, every vehicle pair
goes through the collision check, and every vehicle is compared against every lane to find its
closest lane. Each of those is replaced here by a vectorised *conservative* filter followed by the
unchanged stock scalar code on the few survivors, in stock order:

- the filters compute approximate values with numpy (which may differ from the stock scalar
  arithmetic in the last bits, e.g. BLAS dot products use FMA) and only discard what is provably
  irrelevant by a margin ``_TOL`` far above any rounding error;
- every comparison that the approximations cannot settle by more than ``_TOL`` (near-tied
  distances in an argmin, near-tied coordinates in the neighbour search, the collision test
  itself) is made on values recomputed by the stock code. Where a single candidate survives (the
  closest lane) or the nearest neighbour ahead / behind is ``_TOL`` clear of everyone else (the
  neighbour search, ``_decided``), the outcome is read off directly: it is the stock outcome.

So trajectories, lane indices and crash flags are bit-identical to ``Road`` / ``RoadNetwork``.
Vehicle dynamics are untouched. Supported lane types are exactly ``StraightLane`` and
``CircularLane``; any other lane type is handled by the stock code for that lane.
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, StraightLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import LaneIndex, Road, RoadNetwork
from highway_env.vehicle.objects import Landmark, RoadObject

__all__ = [
    "FastRegulatedRoad",
    "FastRoad",
    "FastRoadNetwork",
    "LaneTable",
    "to_fast",
]

_TOL = 1e-6
"""Safety margin of every vectorised filter [m or rad]; rounding errors are ~1e-12."""

_WRAP_GUARD = 1e-7
"""Circular lanes: angles this close to the +-pi cut of ``local_coordinates`` are recomputed."""

_CELL = 4.0
"""Side of the grid cells of the closest-lane search [m]."""

_REACH = 6.0
"""A cell lists the lanes within this distance of it; farther points use the full search [m]."""

_MAX_CELLS = 200_000
"""Bound of the lazily filled cell cache (cleared when full)."""

_PI = math.pi
_TWO_PI = 2 * math.pi

LanesOffsets = list[tuple[AbstractLane, float]]


# --------------------------------------------------------------------------------------------
# Lane geometry table
# --------------------------------------------------------------------------------------------


@dataclass
class LaneTable:
    """Geometry of every lane of a network as arrays, rows in stock iteration order."""

    indexes: list[LaneIndex]
    lanes: list[AbstractLane]
    row_of: dict[int, int]
    """id(lane) -> row."""
    straight: np.ndarray
    circular: np.ndarray
    other: list[int]
    order: np.ndarray
    """Row of each entry of the concatenated [straight, circular] group arrays."""
    length: np.ndarray
    """Length per group entry (straight then circular)."""
    s_x: np.ndarray
    s_y: np.ndarray
    s_ux: np.ndarray
    s_uy: np.ndarray
    s_vx: np.ndarray
    s_vy: np.ndarray
    s_heading: np.ndarray
    c_x: np.ndarray
    c_y: np.ndarray
    c_radius: np.ndarray
    c_phase: np.ndarray
    c_dir: np.ndarray
    half_width: np.ndarray
    """Per row: width / 2 + 1 (the neighbour search's on-lane margin); nan for other types."""
    s_low: np.ndarray
    """Per row: -VEHICLE_LENGTH."""
    s_high: np.ndarray
    """Per row: length + VEHICLE_LENGTH."""
    geoms: list[tuple]
    """Per row: the parameters used by ``_approx_distance``; () for lanes handled by stock code."""
    always: list[int]
    """Rows that every closest-lane search evaluates with the stock code."""
    c_span: np.ndarray
    """Angular extent of circular lanes [rad]."""
    c_x0: np.ndarray
    c_y0: np.ndarray
    c_x1: np.ndarray
    c_y1: np.ndarray
    cells: dict[tuple[int, int], list[int]] = field(default_factory=dict, repr=False)
    """Lazily filled: grid cell -> rows that may be the closest lane of a point in the cell."""

    @property
    def size(self) -> int:
        return len(self.lanes)


def _f(values: Sequence[float]) -> np.ndarray:
    return np.asarray(values, dtype=np.float64)


def build_lane_table(network: RoadNetwork) -> LaneTable:
    """Arrays describing all lanes of ``network`` (StraightLane / CircularLane vectorised)."""
    indexes: list[LaneIndex] = []
    lanes: list[AbstractLane] = []
    for _from, to_dict in network.graph.items():
        for _to, lane_list in to_dict.items():
            for _id, lane in enumerate(lane_list):
                indexes.append((_from, _to, _id))
                lanes.append(lane)
    straight = [i for i, lane in enumerate(lanes) if type(lane) is StraightLane]
    circular = [i for i, lane in enumerate(lanes) if type(lane) is CircularLane]
    other = [i for i, lane in enumerate(lanes) if type(lane) not in (StraightLane, CircularLane)]
    sl = [lanes[i] for i in straight]
    cl = [lanes[i] for i in circular]
    half_width = np.full(len(lanes), np.nan)
    s_low = np.full(len(lanes), np.nan)
    s_high = np.full(len(lanes), np.nan)
    for i in straight + circular:
        lane = lanes[i]
        half_width[i] = lane.width / 2 + 1
        s_low[i] = -lane.VEHICLE_LENGTH
        s_high[i] = lane.length + lane.VEHICLE_LENGTH
    geoms, always = _lane_geometries(lanes)
    spans = [lane.length / lane.radius if lane.radius > 0 else 0.0 for lane in cl]
    ends = [lane.position(lane.length, 0) for lane in cl]
    starts = [lane.position(0, 0) for lane in cl]
    return LaneTable(
        indexes=indexes,
        lanes=lanes,
        row_of={id(lane): i for i, lane in enumerate(lanes)},
        straight=np.asarray(straight, dtype=np.intp),
        circular=np.asarray(circular, dtype=np.intp),
        other=other,
        order=np.asarray(straight + circular, dtype=np.intp),
        length=_f([lane.length for lane in sl + cl]),
        s_x=_f([lane.start[0] for lane in sl]),
        s_y=_f([lane.start[1] for lane in sl]),
        s_ux=_f([lane.direction[0] for lane in sl]),
        s_uy=_f([lane.direction[1] for lane in sl]),
        s_vx=_f([lane.direction_lateral[0] for lane in sl]),
        s_vy=_f([lane.direction_lateral[1] for lane in sl]),
        s_heading=_f([lane.heading for lane in sl]),
        c_x=_f([lane.center[0] for lane in cl]),
        c_y=_f([lane.center[1] for lane in cl]),
        c_radius=_f([lane.radius for lane in cl]),
        c_phase=_f([lane.start_phase for lane in cl]),
        c_dir=_f([lane.direction for lane in cl]),
        half_width=half_width,
        s_low=s_low,
        s_high=s_high,
        geoms=geoms,
        always=always,
        c_span=_f(spans),
        c_x0=_f([p[0] for p in starts]),
        c_y0=_f([p[1] for p in starts]),
        c_x1=_f([p[0] for p in ends]),
        c_y1=_f([p[1] for p in ends]),
    )


def _lane_geometries(lanes: list[AbstractLane]) -> tuple[list[tuple], list[int]]:
    """Per-lane parameter tuples for the scalar approximation, and the rows it cannot handle."""
    geoms: list[tuple] = []
    always: list[int] = []
    for row, lane in enumerate(lanes):
        geom: tuple[float, ...]
        if type(lane) is StraightLane:
            geom = (
                0,
                float(lane.start[0]),
                float(lane.start[1]),
                float(lane.direction[0]),
                float(lane.direction[1]),
                float(lane.direction_lateral[0]),
                float(lane.direction_lateral[1]),
                float(lane.length),
                float(lane.heading),
            )
        elif type(lane) is CircularLane and 0 < lane.length < _TWO_PI * lane.radius:
            geom = (
                1,
                float(lane.center[0]),
                float(lane.center[1]),
                float(lane.radius),
                float(lane.start_phase),
                float(lane.direction),
                float(lane.length),
            )
        else:
            geom = ()
        if not geom or not all(math.isfinite(x) for x in geom):
            geom = ()
            always.append(row)
        geoms.append(geom)
    return geoms, always


def _approx_distance(geom: tuple, px: float, py: float, heading: float | None) -> float | None:
    """``distance_with_heading`` in plain float arithmetic (close to, not equal to, stock).

    None where the approximation may be far off: the +-pi cut of circular lanes.
    """
    if geom[0] == 0:
        _, sx, sy, ux, uy, vx, vy, length, lane_heading = geom
        dx, dy = px - sx, py - sy
        s = dx * ux + dy * uy
        r = dx * vx + dy * vy
    else:
        _, cx, cy, radius, phase, direction, length = geom
        dx, dy = px - cx, py - cy
        wrapped = (math.atan2(dy, dx) - phase + _PI) % _TWO_PI - _PI
        if abs(wrapped) > _PI - _WRAP_GUARD:
            return None
        s = direction * wrapped * radius
        r = direction * (radius - math.hypot(dx, dy))
        lane_heading = phase + wrapped + direction * (_PI / 2)
    d = abs(r) + (s - length if s > length else 0.0) + (-s if s < 0 else 0.0)
    if heading is not None:
        d += abs((heading - lane_heading + _PI) % _TWO_PI - _PI)
    return d


def _cell_rows(table: LaneTable, ix: int, iy: int) -> list[int]:
    """Rows whose lane curve comes within ``_REACH`` of some point of grid cell (ix, iy).

    The stock distance of a point to a lane is at least its Euclidean distance to the lane's
    curve (|lateral| plus the overshoot along the curve is the length of a path to the curve), so
    a lane left out has stock distance > ``_REACH`` everywhere in the cell.
    """
    qx, qy = (ix + 0.5) * _CELL, (iy + 0.5) * _CELL
    straight_len = table.length[: len(table.straight)]
    t = np.clip((qx - table.s_x) * table.s_ux + (qy - table.s_y) * table.s_uy, 0, straight_len)
    dist_s = np.hypot(qx - (table.s_x + t * table.s_ux), qy - (table.s_y + t * table.s_uy))
    dx, dy = qx - table.c_x, qy - table.c_y
    offset = (table.c_dir * (np.arctan2(dy, dx) - table.c_phase)) % _TWO_PI
    ring = np.abs(np.hypot(dx, dy) - table.c_radius)
    ends = np.minimum(
        np.hypot(qx - table.c_x0, qy - table.c_y0), np.hypot(qx - table.c_x1, qy - table.c_y1)
    )
    dist_c = np.where(offset <= table.c_span, ring, ends)
    reach = _REACH + _CELL * math.sqrt(0.5) + _TOL
    near = table.order[np.concatenate((dist_s, dist_c)) <= reach].tolist()
    return sorted(set(near) - set(table.always)) + table.always


def _closest_rows_local(
    table: LaneTable, px: float, py: float, heading: float | None
) -> list[int] | None:
    """Candidate rows from the point's grid cell; None when the cell cannot decide."""
    if not (math.isfinite(px) and math.isfinite(py)):
        return None
    key = (math.floor(px / _CELL), math.floor(py / _CELL))
    rows = table.cells.get(key)
    if rows is None:
        if len(table.cells) >= _MAX_CELLS:
            table.cells.clear()
        rows = _cell_rows(table, *key)
        table.cells[key] = rows
    best = math.inf
    scored: list[tuple[int, float]] = []
    exact: list[int] = []
    geoms = table.geoms
    for row in rows:
        geom = geoms[row]
        d = _approx_distance(geom, px, py, heading) if geom else None
        if d is None:
            exact.append(row)
        else:
            scored.append((row, d))
            if d < best:
                best = d
    if not best + _TOL < _REACH:
        return None
    limit = best + _TOL
    return sorted([row for row, d in scored if d <= limit] + exact)


def _wrap(x: np.ndarray) -> np.ndarray:
    return (x + _PI) % _TWO_PI - _PI


def _lane_coordinates(
    table: LaneTable, px: np.ndarray, py: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Approximate (s, lateral, phi, unsure) of points in every lane, group order.

    Shapes are (lanes, points). ``phi`` is the wrapped polar angle of circular lanes (empty for
    straight ones). ``unsure`` flags circular entries near the +-pi cut where the stock wrap may
    land on the other branch (s then jumps by 2 pi R).
    """
    dx = px[None, :] - table.s_x[:, None]
    dy = py[None, :] - table.s_y[:, None]
    s_s = dx * table.s_ux[:, None] + dy * table.s_uy[:, None]
    r_s = dx * table.s_vx[:, None] + dy * table.s_vy[:, None]
    cdx = px[None, :] - table.c_x[:, None]
    cdy = py[None, :] - table.c_y[:, None]
    phase = table.c_phase[:, None]
    wrapped = _wrap(np.arctan2(cdy, cdx) - phase)
    direction = table.c_dir[:, None]
    radius = table.c_radius[:, None]
    s_c = direction * wrapped * radius
    r_c = direction * (radius - np.hypot(cdx, cdy))
    unsure = np.abs(wrapped) > _PI - _WRAP_GUARD
    return (
        np.concatenate((s_s, s_c)),
        np.concatenate((r_s, r_c)),
        wrapped + phase,
        unsure,
    )


# --------------------------------------------------------------------------------------------
# Network
# --------------------------------------------------------------------------------------------


class FastRoadNetwork(RoadNetwork):
    """RoadNetwork with a vectorised, stock-identical ``get_closest_lane_index``.

    The lane table is built lazily and rebuilt after ``add_lane``. Code that edits ``graph``
    directly after the first query must call ``invalidate()``.
    """

    def __init__(self) -> None:
        super().__init__()
        self._version = 0
        self._table: LaneTable | None = None
        self._table_key: tuple[int, int, int] | None = None
        self._offsets: dict[tuple[LaneIndex, bool], LanesOffsets] = {}

    @classmethod
    def from_network(cls, network: RoadNetwork) -> FastRoadNetwork:
        """A FastRoadNetwork over the same graph (same node order, same lane objects)."""
        fast = cls()
        fast.graph = {
            _from: {_to: list(lanes) for _to, lanes in to_dict.items()}
            for _from, to_dict in network.graph.items()
        }
        return fast

    def add_lane(self, _from: str, _to: str, lane: AbstractLane) -> None:
        super().add_lane(_from, _to, lane)
        self.invalidate()

    def invalidate(self) -> None:
        """Drop the cached lane table and lane-offset lists (call after editing ``graph``)."""
        self._version = getattr(self, "_version", 0) + 1
        self._table, self._table_key, self._offsets = None, None, {}

    def lane_table(self) -> LaneTable:
        """The lane table, rebuilt after ``add_lane`` / ``invalidate`` or a new ``graph`` dict."""
        key = (self._version, id(self.graph), len(self.graph))
        table = self._table
        if table is None or self._table_key != key:
            table = build_lane_table(self)
            self._table, self._table_key, self._offsets = table, key, {}
        return table

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        for key in ("_table", "_table_key", "_offsets"):
            state.pop(key, None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._version = state.get("_version", 0)
        self._table, self._table_key, self._offsets = None, None, {}

    def cached_offsets(self, key: tuple[LaneIndex, bool]) -> LanesOffsets | None:
        self.lane_table()  # refreshes the caches if the graph object changed
        return self._offsets.get(key)

    def store_offsets(self, key: tuple[LaneIndex, bool], value: LanesOffsets) -> None:
        self._offsets[key] = value

    def get_closest_lane_index(
        self, position: np.ndarray, heading: float | None = None
    ) -> LaneIndex:
        table = self.lane_table()
        px, py = float(position[0]), float(position[1])
        h = None if heading is None else float(heading)
        rows = _closest_rows_local(table, px, py, h)
        if rows is None:
            rows = _closest_candidates(table, px, py, h)
        if rows is None:
            return super().get_closest_lane_index(position, heading)
        if len(rows) == 1:
            return table.indexes[rows[0]]
        distances = [table.lanes[i].distance_with_heading(position, heading) for i in rows]
        return table.indexes[rows[int(np.argmin(distances))]]


def _closest_candidates(
    table: LaneTable, px: float, py: float, heading: float | None
) -> list[int] | None:
    """Rows (stock order) whose stock distance may be the minimum; None: use the stock loop.

    Candidates are the rows within ``_TOL`` of the smallest reliable approximate distance, plus
    every row whose approximation is unreliable (other lane types, circular lanes at the wrap
    cut). A row left out has a stock distance above the minimum, so the stock argmin (first
    minimum) over the candidates in stock order is the stock argmin over all rows.
    """
    s, r, phi, unsure = _lane_coordinates(table, np.array([px]), np.array([py]))
    s, r = s[:, 0], r[:, 0]
    d = np.abs(r) + np.maximum(s - table.length, 0) + np.maximum(-s, 0)
    if heading is not None:
        lane_heading = np.concatenate((table.s_heading, phi[:, 0] + table.c_dir * (_PI / 2)))
        d += np.abs(_wrap(heading - lane_heading))
    rows = list(table.other)
    unsure = unsure[:, 0]
    if unsure.any():
        unreliable = np.zeros(len(d), dtype=bool)
        unreliable[len(table.straight) :] = unsure
        rows += table.order[unreliable].tolist()
        d[unreliable] = np.inf
        if unreliable.all():
            return sorted(rows)
    if len(d):
        best = d.min()
        if not np.isfinite(best):
            return None
        rows += table.order[d <= best + _TOL].tolist()
    return sorted(rows)


# --------------------------------------------------------------------------------------------
# Neighbour index
# --------------------------------------------------------------------------------------------


@dataclass
class _LaneMembers:
    """Entities possibly on one lane (margin 1) at the snapshot, with approximate s."""

    entities: list[int]
    sure: list[bool]
    """True: certainly on the lane by the stock ``on_lane(margin=1)``."""
    s: list[float]


@dataclass
class _Group:
    """The entities a neighbour search over one list of (lane, offset) may match.

    Each entity belongs to the first searched lane it is on (stock ``break``); ``tries`` lists
    the lanes it may be on, in search order, up to the first one it is certainly on.
    """

    tries: dict[int, LanesOffsets]
    values: list[float]
    """s_v + offset of the entities certainly on their first lane, ascending."""
    certain: list[int]
    """Those entities, in ``values`` order."""
    uncertain: list[int]
    lane: AbstractLane
    """The searched lane (first of the list)."""
    row: int | None
    """Its lane-table row (None: not in the table)."""


def _group(index: _NeighbourIndex, lanes_offsets: LanesOffsets) -> _Group:
    tries: dict[int, LanesOffsets] = {}
    first: dict[int, tuple[bool, float]] = {}
    for pair in lanes_offsets:
        members = index.lane_members(pair[0])
        for k, sure, s_v in zip(members.entities, members.sure, members.s, strict=True):
            if k not in first:
                first[k] = (sure, s_v + pair[1])
                tries[k] = [pair]
            elif not first[k][0]:
                tries[k].append(pair)
    pairs = sorted((a, k) for k, (sure, a) in first.items() if sure)
    uncertain = [k for k, (sure, _) in first.items() if not sure]
    lane = lanes_offsets[0][0]
    row = index.table.row_of.get(id(lane))
    return _Group(tries, [a for a, _ in pairs], [k for _, k in pairs], uncertain, lane, row)


@dataclass
class _NeighbourIndex:
    """Snapshot of entity positions with per-lane membership, valid until positions change."""

    vehicles: list
    objects: list
    n_vehicles: int
    n_objects: int
    entities: list[RoadObject]
    positions: np.ndarray
    table: LaneTable
    pos_of: dict[int, int]
    duplicates: bool
    bounds: list[int] = field(repr=False)
    """Row r's members are flat entries bounds[r]:bounds[r + 1]."""
    flat_k: list[int] = field(repr=False)
    flat_sure: list[bool] = field(repr=False)
    flat_s: list[float] = field(repr=False)
    s: np.ndarray = field(repr=False)
    """Approximate s per (lane row, entity)."""
    reliable: np.ndarray = field(repr=False)
    """Where ``s`` is within rounding of the stock value (not at an arc's cut, not another type)."""
    members: dict[int, _LaneMembers] = field(default_factory=dict, repr=False)
    groups: dict[tuple, _Group] = field(default_factory=dict, repr=False)

    def lane_members(self, lane: AbstractLane) -> _LaneMembers:
        row = self.table.row_of.get(id(lane))
        if row is None:  # not in the table: every entity is an uncertain candidate
            everyone = list(range(len(self.entities)))
            return _LaneMembers(everyone, [False] * len(everyone), [0.0] * len(everyone))
        cached = self.members.get(row)
        if cached is None:
            lo, hi = self.bounds[row], self.bounds[row + 1]
            cached = _LaneMembers(self.flat_k[lo:hi], self.flat_sure[lo:hi], self.flat_s[lo:hi])
            self.members[row] = cached
        return cached

    def approx_s(self, row: int | None, k: int | None) -> float | None:
        """The approximate s of entity k on lane row ``row``; None where it may be far off."""
        if row is None or k is None or not self.reliable.item(row, k):
            return None
        return self.s.item(row, k)

    def matches(self, entities: list[RoadObject], positions: np.ndarray) -> bool:
        return (
            len(entities) == len(self.entities)
            and all(a is b for a, b in zip(entities, self.entities, strict=True))
            and np.array_equal(positions, self.positions)
        )


def _entities(road: Road) -> list[RoadObject]:
    return [v for v in road.vehicles + road.objects if not isinstance(v, Landmark)]


def _positions(entities: list[RoadObject]) -> np.ndarray | None:
    if not entities:
        return np.zeros((0, 2))
    positions = np.array([v.position for v in entities], dtype=np.float64)
    if positions.shape != (len(entities), 2):
        return None
    return positions


def _membership(
    table: LaneTable, positions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(s, maybe, sure, reliable) per (lane row, entity) for the stock ``on_lane(margin=1)``.

    ``maybe`` is False only where the stock test is certainly False, ``sure`` True only where it
    is certainly True (margins ``_TOL``); circular lanes near their +-pi cut are never sure.
    ``reliable``: ``s`` is within rounding of the stock value (finite, not at an arc's cut, not
    a lane type handled by stock code).
    """
    s_group, r_group, _, unsure = _lane_coordinates(
        table, np.ascontiguousarray(positions[:, 0]), np.ascontiguousarray(positions[:, 1])
    )
    n, m = table.size, len(positions)
    s = np.zeros((n, m))
    lat = np.zeros((n, m))
    s[table.order] = s_group
    lat[table.order] = np.abs(r_group)
    low, high = table.s_low[:, None], table.s_high[:, None]
    half = table.half_width[:, None]
    maybe = (lat <= half + _TOL) & (s >= low - _TOL) & (s < high + _TOL)
    sure = (lat <= half - _TOL) & (s >= low + _TOL) & (s < high - _TOL)
    reliable = np.isfinite(s)
    if len(table.circular):
        rows = table.circular
        maybe[rows] |= unsure & (lat[rows] <= half[rows] + _TOL)
        sure[rows] &= ~unsure
        reliable[rows] &= ~unsure
    if table.other:
        maybe[table.other] = True
        sure[table.other] = False
        reliable[table.other] = False
    return s, maybe, sure, reliable


def _build_index(
    road: Road, table: LaneTable, entities: list[RoadObject], positions: np.ndarray
) -> _NeighbourIndex:
    s, maybe, sure, reliable = _membership(table, positions)
    rows, cols = np.nonzero(maybe)  # row-major: by lane row, then entity (stock) order
    bounds = np.searchsorted(rows, np.arange(table.size + 1)).tolist()
    ids = [id(v) for v in entities]
    return _NeighbourIndex(
        vehicles=road.vehicles,
        objects=road.objects,
        n_vehicles=len(road.vehicles),
        n_objects=len(road.objects),
        entities=entities,
        positions=positions,
        table=table,
        pos_of={key: k for k, key in enumerate(ids)},
        duplicates=len(set(ids)) != len(ids),
        bounds=bounds,
        flat_k=cols.tolist(),
        flat_sure=sure[rows, cols].tolist(),
        flat_s=s[rows, cols].tolist(),
        s=s,
        reliable=reliable,
    )


Plan = list[tuple[int, LanesOffsets]]
"""Entities to scan exactly (stock order), each with the searched lanes it may be on."""


def _scan(
    entities: list[RoadObject], plan: Plan, vehicle: RoadObject, s: float
) -> tuple[RoadObject | None, RoadObject | None]:
    """The stock loop of ``Road.neighbour_vehicles`` over the planned entities and lanes.

    A lane left out of an entity's plan is one the entity is certainly not on, where the stock
    loop would ``continue`` anyway.
    """
    s_front = s_rear = None
    v_front = v_rear = None
    for k, lanes_offsets in plan:
        v = entities[k]
        if v is vehicle:
            continue
        for search_lane, offset in lanes_offsets:
            s_v, lat_v = search_lane.local_coordinates(v.position)
            if not search_lane.on_lane(v.position, s_v, lat_v, margin=1):
                continue
            s_v += offset
            if s <= s_v and (s_front is None or s_v <= s_front):
                s_front = s_v
                v_front = v
            if s_v < s and (s_rear is None or s_v > s_rear):
                s_rear = s_v
                v_rear = v
            break
    return v_front, v_rear


def _plan(index: _NeighbourIndex, group: _Group, s: float, vehicle: RoadObject) -> Plan:
    """Entities that may be the front / rear neighbour or tie with it, with their lanes.

    Uncertain entities are always kept. Among the certain ones only those within ``_TOL`` of
    the best front (smallest s_v >= s) or the best rear (largest s_v < s) are kept: the stock
    comparisons select among exactly those (ties included), so the stock loop over the kept
    entities returns the stock result. The searching vehicle itself is skipped when bounding.
    """
    tries = group.tries
    if len(tries) <= 4 or index.duplicates:
        return sorted(tries.items())
    self_k = index.pos_of.get(id(vehicle), -1)
    values, ids = group.values, group.certain
    n = len(values)
    j = bisect_left(values, s + _TOL)
    while j < n and ids[j] == self_k:
        j += 1
    hi = bisect_right(values, values[j] + _TOL) if j < n else n
    i = bisect_left(values, s - _TOL) - 1
    while i >= 0 and ids[i] == self_k:
        i -= 1
    lo = bisect_left(values, values[i] - _TOL) if i >= 0 else 0
    return [(k, tries[k]) for k in sorted(group.uncertain + ids[lo:hi])]


def _next_other(ids: list[int], m: int, step: int, self_k: int) -> int:
    """The first position from ``m`` on (moving by ``step``) not holding the searching entity."""
    while 0 <= m < len(ids) and ids[m] == self_k:
        m += step
    return m


def _decided(
    index: _NeighbourIndex, group: _Group, s: float, vehicle: RoadObject
) -> tuple[RoadObject | None, RoadObject | None] | None:
    """The stock result read off the approximate values alone, or None when they cannot tell.

    When every entity of the group is certainly on its first searched lane, the one nearest
    ahead lies ``_TOL`` beyond ``s`` and ``_TOL`` before any other one, and likewise the one
    nearest behind, the stock comparisons on the exact values select exactly those two, so the
    exact scan can be skipped. ``s`` may be the stock value or the snapshot's approximation:
    every approximation errs by far less than ``_TOL`` / 2.
    """
    if group.uncertain or index.duplicates:
        return None
    values, ids = group.values, group.certain
    n = len(values)
    self_k = index.pos_of.get(id(vehicle), -1)
    ahead = bisect_left(values, s + _TOL)
    behind = bisect_left(values, s - _TOL) - 1
    if _next_other(ids, behind + 1, 1, self_k) < ahead:  # an entity too close to s to classify
        return None
    ahead = _next_other(ids, ahead, 1, self_k)
    front = None
    if ahead < n:
        runner_up = _next_other(ids, ahead + 1, 1, self_k)
        if runner_up < n and values[runner_up] <= values[ahead] + _TOL:
            return None
        front = index.entities[ids[ahead]]
    behind = _next_other(ids, behind, -1, self_k)
    rear = None
    if behind >= 0:
        runner_up = _next_other(ids, behind - 1, -1, self_k)
        if runner_up >= 0 and values[runner_up] >= values[behind] - _TOL:
            return None
        rear = index.entities[ids[behind]]
    return front, rear


# --------------------------------------------------------------------------------------------
# Road
# --------------------------------------------------------------------------------------------


def _stock_collisions(road: Road, dt: float) -> None:
    for i, vehicle in enumerate(road.vehicles):
        for other in road.vehicles[i + 1 :]:
            vehicle.handle_collisions(other, dt)
        for other in road.objects:
            vehicle.handle_collisions(other, dt)


def _has_stock_collision_code(vehicle: RoadObject) -> bool:
    cls = type(vehicle)
    return (
        cls.handle_collisions is RoadObject.handle_collisions
        and cls._is_colliding is RoadObject._is_colliding
    )


def _collision_pairs(road: Road, dt: float) -> list[tuple[int, int]] | None:
    """Pairs (i, j) in stock order that may pass the stock spherical pre-check; j >= n: object.

    ``RoadObject._is_colliding`` returns (False, False, 0) with no side effect when
    ``|p_j - p_i| > (diag_i + diag_j) / 2 + speed_i * dt``, so such pairs can be skipped.
    Positions, speeds and diagonals are not changed by ``handle_collisions``, so the filter can be
    computed for all pairs up front. None: no vectorised filter possible (use the stock loop).
    """
    vehicles, objects = road.vehicles, road.objects
    n = len(vehicles)
    if not all(_has_stock_collision_code(v) for v in vehicles):
        return None
    everyone = vehicles + objects
    positions = _positions(everyone)
    if positions is None:
        return None
    diagonal = np.array([o.diagonal for o in everyone], dtype=np.float64)
    speed = np.array([v.speed for v in vehicles], dtype=np.float64)
    dx = positions[None, :, 0] - positions[:n, None, 0]
    dy = positions[None, :, 1] - positions[:n, None, 1]
    distance = np.sqrt(dx * dx + dy * dy)
    threshold = (diagonal[:n, None] + diagonal[None, :]) / 2 + speed[:, None] * dt
    with np.errstate(invalid="ignore"):
        keep = ~(distance > threshold + _TOL)
    keep[:, :n] &= np.triu(np.ones((n, n), dtype=bool), k=1)
    rows, cols = np.nonzero(keep)
    return list(zip(rows.tolist(), cols.tolist(), strict=True))


class FastRoad(Road):
    """A Road whose neighbour search and collision checks return exactly the stock results.

    Neighbour queries use a snapshot of all entity positions with per-lane membership. The
    snapshot is rebuilt (or validated) at the start of ``act()``, trusted during ``act()``
    (vehicles decide on positions that do not move there; only the lengths and identities of
    the ``vehicles`` / ``objects`` lists are re-checked), dropped by ``step()``, and validated
    against current positions on every query made outside ``act()``. Set ``VALIDATE_IN_ACT``
    for vehicle classes whose ``act()`` moves entities or edits the lists in place.
    """

    VALIDATE_IN_ACT: bool = False
    """Validate the snapshot against current positions on every query, also during act()."""

    def __init__(
        self,
        network: RoadNetwork = None,
        vehicles: list | None = None,
        road_objects: list | None = None,
        np_random: np.random.RandomState | None = None,
        record_history: bool = False,
        neighbour_vehicles_connected_lanes: bool = False,
    ) -> None:
        super().__init__(
            network,
            vehicles,
            road_objects,
            np_random,
            record_history,
            neighbour_vehicles_connected_lanes,
        )
        self._reset_fast_state()

    def _reset_fast_state(self) -> None:
        self._index: _NeighbourIndex | None = None
        self._in_act = False
        self._plain_table: tuple[tuple, LaneTable] | None = None

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        for key in ("_index", "_in_act", "_plain_table"):
            state.pop(key, None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._reset_fast_state()

    # -- lanes -------------------------------------------------------------------------------

    def _lane_table(self) -> LaneTable:
        network = self.network
        if isinstance(network, FastRoadNetwork):
            return network.lane_table()
        key = (
            id(network),
            id(network.graph),
            tuple(
                id(lane) for lanes in network.graph.values() for ls in lanes.values() for lane in ls
            ),
        )
        cached = getattr(self, "_plain_table", None)
        if cached is None or cached[0] != key:
            cached = (key, build_lane_table(network))
            self._plain_table = cached
        return cached[1]

    def _lanes_offsets(self, lane_index: LaneIndex, lane: AbstractLane) -> LanesOffsets:
        """The stock list of (lane, offset) searched by ``neighbour_vehicles``."""
        connected = bool(self.neighbour_vehicles_connected_lanes)
        network = self.network
        key = (lane_index, connected)
        if isinstance(network, FastRoadNetwork):
            cached = network.cached_offsets(key)
            if cached is not None and cached[0][0] is lane:
                return cached
        lanes_offsets: LanesOffsets = [(lane, 0)]
        if connected:
            _from, _to, _id = lane_index
            for next_lanes in network.graph.get(_to, {}).values():
                if _id < len(next_lanes):
                    lanes_offsets.append((next_lanes[_id], lane.length))
                elif next_lanes:
                    lanes_offsets.append((next_lanes[0], lane.length))
            for to_dict in network.graph.values():
                if _from in to_dict:
                    prev_lanes = to_dict[_from]
                    if _id < len(prev_lanes):
                        prev_lane = prev_lanes[_id]
                    elif prev_lanes:
                        prev_lane = prev_lanes[0]
                    else:
                        continue
                    lanes_offsets.append((prev_lane, -prev_lane.length))
        if isinstance(network, FastRoadNetwork):
            network.store_offsets(key, lanes_offsets)
        return lanes_offsets

    # -- neighbour index ---------------------------------------------------------------------

    def _current_index(self) -> _NeighbourIndex | None:
        index = getattr(self, "_index", None)
        if (
            self._in_act
            and not self.VALIDATE_IN_ACT
            and index is not None
            and index.vehicles is self.vehicles
            and index.objects is self.objects
            and index.n_vehicles == len(self.vehicles)
            and index.n_objects == len(self.objects)
        ):
            return index
        entities = _entities(self)
        positions = _positions(entities)
        if positions is None:
            self._index = None
            return None
        table = self._lane_table()
        if index is not None and index.table is table and index.matches(entities, positions):
            index.vehicles, index.objects = self.vehicles, self.objects
            index.n_vehicles, index.n_objects = len(self.vehicles), len(self.objects)
            return index
        self._index = _build_index(self, table, entities, positions)
        return self._index

    def neighbour_vehicles(
        self, vehicle: RoadObject, lane_index: LaneIndex = None
    ) -> tuple[RoadObject | None, RoadObject | None]:
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        if not isinstance(lane_index, tuple) or len(lane_index) != 3 or lane_index[2] is None:
            return super().neighbour_vehicles(vehicle, lane_index)
        index = self._current_index()
        if index is None:
            return super().neighbour_vehicles(vehicle, lane_index)
        key = (lane_index, bool(self.neighbour_vehicles_connected_lanes))
        group = index.groups.get(key)
        if group is None:
            lane = self.network.get_lane(lane_index)
            group = index.groups[key] = _group(index, self._lanes_offsets(lane_index, lane))
        # Usually the snapshot's approximate s of the vehicle decides (see _decided); else the
        # stock s and, where even that cannot decide, the stock loop over the candidates.
        s_approx = index.approx_s(group.row, index.pos_of.get(id(vehicle)))
        if s_approx is not None:
            decided = _decided(index, group, s_approx, vehicle)
            if decided is not None:
                return decided
        s = group.lane.local_coordinates(vehicle.position)[0]
        decided = _decided(index, group, s, vehicle)
        if decided is not None:
            return decided
        return _scan(index.entities, _plan(index, group, s, vehicle), vehicle, s)

    # -- simulation --------------------------------------------------------------------------

    def act(self) -> None:
        """Decide the actions of each entity on the road (stock order)."""
        self._in_act = False
        self._current_index()
        self._in_act = True
        try:
            for vehicle in self.vehicles:
                vehicle.act()
        finally:
            self._in_act = False

    def step(self, dt: float) -> None:
        """Stock ``Road.step``: vehicle steps, then collision checks on pre-filtered pairs."""
        self._index = None
        self._in_act = False
        for vehicle in self.vehicles:
            vehicle.step(dt)
        pairs = _collision_pairs(self, dt)
        if pairs is None:
            _stock_collisions(self, dt)
            return
        vehicles, objects, n = self.vehicles, self.objects, len(self.vehicles)
        for i, j in pairs:
            vehicles[i].handle_collisions(vehicles[j] if j < n else objects[j - n], dt)


class FastRegulatedRoad(RegulatedRoad, FastRoad):
    """RegulatedRoad (intersection priorities) on top of FastRoad."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._reset_fast_state()


def to_fast(road: Road) -> Road:
    """Convert a stock Road / RegulatedRoad in place (class swap) and give it a FastRoadNetwork.

    Vehicles keep referring to the same road object; the network becomes a FastRoadNetwork over
    the same lane objects. Returns the road.
    """
    if isinstance(road, FastRoad):
        return road
    if type(road) is Road:
        road.__class__ = FastRoad
    elif type(road) is RegulatedRoad:
        road.__class__ = FastRegulatedRoad
    else:
        raise TypeError(f"to_fast: unsupported road class {type(road).__name__}")
    if road.network is not None and not isinstance(road.network, FastRoadNetwork):
        road.network = FastRoadNetwork.from_network(road.network)
    road._reset_fast_state()
    return road
