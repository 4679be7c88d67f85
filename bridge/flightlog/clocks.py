"""One time line for vehicles whose autopilots keep clocks of their own (pure).

A bridge stamps its records with its autopilot's time since boot (docs/bridge.md, "Time"):
on the mock every vehicle shares the simulator's clock, but real SITL instances (and real
vehicles) boot one after another, so their logs do not share a time line. Measured in a
merged log of eight ArduCopter SITL instances at 4x, the clocks stood up to 4.7 s apart;
compared sample by sample, two vehicles 8.9 m apart at their closest looked 4.2 m apart.

The log holds what aligns them: every guidance record lists where the bridge saw each
peer at that step, the peer's own GLOBAL_POSITION_INT carried to the step's time, so at
the viewer's time t it is where the peer's own state says it was at the peer's time
t - d. ``d`` is found by a search: the shift that brings the peer's logged track onto
the viewer's view of it, over the samples where the peer moves (at rest every shift
fits). It is the clocks' offset plus the report's delay on the way (at 6x on the mock,
0.1 s of simulated time), so it is measured both ways, as NTP does: the reference (the
lowest system id) seeing the peer gives offset + delay, the peer seeing the reference
delay - offset, and half their difference is the offset. A vehicle's records are moved
by it onto the reference's time line; with one way only, the one way is used. A shift
under ``APPLY_MIN_S`` (half a position period at 10 Hz) is not applied, so logs of one
shared clock (the mock's) analyse as before.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

__all__ = ["APPLY_MIN_S", "MOVING_M_S", "SEARCH_S", "clock_shift_s", "clock_shifts_s"]

Array = NDArray[np.float64]

#: shifts smaller than this are not applied (see the module docstring)
APPLY_MIN_S = 0.05
#: a peer is compared only where it moves faster than this
MOVING_M_S = 0.5
#: the clocks searched: up to this far apart, in steps of ``COARSE_S``, then ``FINE_S``
SEARCH_S = 60.0
COARSE_S = 0.05
FINE_S = 0.002
#: fewer moving samples than this decide nothing (shift 0)
MIN_SAMPLES = 10
#: the coarse search compares at most this many samples (evenly spread), this many
#: shifts at a time (a few MB of arrays)
COARSE_SAMPLES = 300
COARSE_BLOCK = 600
#: a best match further off than this (RMS, m) is no match: clocks apart by more than
#: ``SEARCH_S``, or a view that is not of that peer; nothing is decided
MATCH_RMS_M = 1.0


def clock_shift_s(
    view_t_s: Array, view_ne_m: Array, track_t_s: Array, track_ne_m: Array, track_vel: Array
) -> float | None:
    """d such that the track (the peer's own states, on its clock) at t - d matches the
    view of it at t (the viewer's clock); None when the peer never moved enough to say.

    view_t_s (K,), view_ne_m (K, 2); track_t_s (M,), track_ne_m (M, 2), track_vel (M, 2).
    """
    if view_t_s.size == 0 or track_t_s.size < 2:
        return None
    speed = np.hypot(track_vel[:, 0], track_vel[:, 1])
    track = (track_t_s, track_ne_m, speed)
    stride = max(1, view_t_s.size // COARSE_SAMPLES)
    t_few, ne_few = view_t_s[::stride], view_ne_m[::stride]
    coarse = np.arange(-SEARCH_S, SEARCH_S + COARSE_S / 2, COARSE_S)
    costs = np.concatenate([
        _costs(block, t_few, ne_few, *track)
        for block in np.array_split(coarse, max(1, coarse.size // COARSE_BLOCK))
    ])  # fmt: skip
    if not np.isfinite(costs).any():
        return None
    best = float(coarse[int(np.argmin(costs))])
    fine = best + np.arange(-COARSE_S, COARSE_S + FINE_S / 2, FINE_S)
    fine_costs = _costs(fine, view_t_s, view_ne_m, *track)
    k = int(np.argmin(fine_costs))
    if not fine_costs[k] <= MATCH_RMS_M**2:
        return None
    return float(fine[k])


def _costs(
    shifts: Array, t: Array, ne: Array, track_t_s: Array, track_ne_m: Array, speed: Array
) -> Array:
    """For every shift d at once (one interpolation over shifts x samples), the mean
    squared miss between the track at t - d and the view ``ne`` at t, over the samples
    where the track is inside its span and moving; inf below ``MIN_SAMPLES`` of them."""
    tt = (t[None, :] - shifts[:, None]).ravel()
    inside = ((tt >= track_t_s[0]) & (tt <= track_t_s[-1])).reshape(shifts.size, -1)
    moving = inside & (np.interp(tt, track_t_s, speed).reshape(inside.shape) > MOVING_M_S)
    n = np.interp(tt, track_t_s, track_ne_m[:, 0]).reshape(inside.shape) - ne[None, :, 0]
    e = np.interp(tt, track_t_s, track_ne_m[:, 1]).reshape(inside.shape) - ne[None, :, 1]
    count = np.count_nonzero(moving, axis=1)
    total = np.where(moving, n * n + e * e, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count >= MIN_SAMPLES, total / np.maximum(count, 1), np.inf)


def clock_shifts_s(
    views: Mapping[int, tuple[Array, Array]],
    views_of_ref: Mapping[int, tuple[Array, Array]],
    ref: int | None,
    tracks: Mapping[int, tuple[Array, Array, Array]],
) -> dict[int, float]:
    """Per sysid, the shift that puts its records on the reference's time line (reference
    time = own time + shift), for every vehicle whose shift was found and is at least
    ``APPLY_MIN_S``. ``views``: peer -> (t_s, ne_m) as the reference ``ref`` saw it;
    ``views_of_ref``: viewer -> (t_s, ne_m) of the reference as that viewer saw it;
    ``tracks``: sysid -> (t_s, ne_m, vel_ne_m_s) of its own states."""
    out: dict[int, float] = {}
    for peer, (vt, vne) in sorted(views.items()):
        if peer not in tracks:
            continue
        there = clock_shift_s(vt, vne, *tracks[peer])
        if there is None:
            continue
        back = None
        if ref is not None and ref in tracks and peer in views_of_ref:
            back = clock_shift_s(*views_of_ref[peer], *tracks[ref])
        d = there if back is None else 0.5 * (there - back)
        if abs(d) >= APPLY_MIN_S:
            out[peer] = d
    return out
