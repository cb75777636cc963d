"""Per-episode consistency rules shared by the shard writer and the validator.

The world ends every episode with exactly one of: terminated (crash or off-road) or truncated
(`max_steps` reached, which is what "success" means). A stored episode therefore has its only
`terminals`/`timeouts` flag on its last row, `next_observations[t] == observations[t + 1]`
inside the episode, and an index row that agrees with its arrays.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from didrive.data.schema import END_CAUSES, NONE, OFFROAD, UNTYPED, EpisodeMeta

RETURN_RTOL = 1e-4
RETURN_ATOL = 1e-2
"""Index return vs float32 reward sum: the collector sums float64 rewards, files keep float32."""


def nonfinite_problem(name: str, array: np.ndarray, row_offset: int = 0) -> str | None:
    """'<name> has NaN/inf at row r' for a float array with a non-finite value, else None."""
    if array.dtype.kind != "f":
        return None
    finite = np.isfinite(array)
    if finite.all():
        return None
    rows = np.flatnonzero(~finite.reshape(len(array), -1).all(axis=1))
    count = int((~finite).sum())
    return f"{name} has {count} NaN/inf value(s), first at row {row_offset + int(rows[0])}"


def episode_problems(
    meta: EpisodeMeta, arrays: Mapping[str, np.ndarray], infos: Mapping[str, np.ndarray]
) -> list[str]:
    """Everything wrong with one episode's boundary flags, continuity and index row."""
    where = f"episode {meta.episode_id}"
    if meta.length < 1:
        return [f"{where}: length {meta.length} < 1"]
    problems: list[str] = []
    terminals = np.asarray(arrays["terminals"], dtype=bool)
    timeouts = np.asarray(arrays["timeouts"], dtype=bool)
    early = np.flatnonzero(terminals[:-1] | timeouts[:-1])
    if early.size:
        problems.append(
            f"{where}: terminal/timeout flag at step {int(early[0])} before its last step "
            f"{meta.length - 1} (bad episode boundary)"
        )
    if terminals[-1] == timeouts[-1]:
        problems.append(
            f"{where}: last step must have exactly one of terminals/timeouts set, got "
            f"terminal={bool(terminals[-1])} timeout={bool(timeouts[-1])}"
        )
    obs, next_obs = arrays["observations"], arrays["next_observations"]
    if meta.length > 1 and not np.array_equal(next_obs[:-1], obs[1:]):
        step = int(np.flatnonzero((next_obs[:-1] != obs[1:]).any(axis=1))[0])
        problems.append(
            f"{where}: next_observations[{step}] != observations[{step + 1}] (rows out of order?)"
        )
    crashed, offroad = bool(infos["crashed"][-1]), bool(infos["offroad"][-1])
    expected = {
        "success": bool(timeouts[-1]),
        "collision": crashed,
        "offroad": offroad,
    }
    for field, value in expected.items():
        if bool(getattr(meta, field)) != value:
            stored = getattr(meta, field)
            problems.append(f"{where}: index says {field}={stored}, arrays say {value}")
    cause = meta.end_cause
    consistent = (
        cause in END_CAUSES
        and (cause == NONE) == (not crashed and not offroad)
        and (cause == OFFROAD) == (offroad and not crashed)
    )
    if cause != UNTYPED and not consistent:
        problems.append(f"{where}: end_cause {cause!r} but crashed={crashed} offroad={offroad}")
    if bool(terminals[-1]) != (crashed or offroad):
        problems.append(
            f"{where}: terminal={bool(terminals[-1])} but crashed={crashed} offroad={offroad}"
        )
    total = float(np.asarray(arrays["rewards"], dtype=np.float64).sum())
    if not np.isclose(meta.episode_return, total, rtol=RETURN_RTOL, atol=RETURN_ATOL):
        problems.append(
            f"{where}: index return {meta.episode_return:.4f} != sum of rewards {total:.4f}"
        )
    return problems
