"""Lanes of BSDF probes: every (point, direction) pair of a probe is a lane of one BSDF call.

A kernel that calls a BSDF once per probe direction holds one virtual call per direction, each
taking in every BSDF of the scene, and compiles for seconds on every scene load; one call over
P x w lanes (probe-major: lane = k w + j for probe k of point j) compiles once, in a fraction of
that (docs/design.md, "Fewer virtual calls per kernel"). The points go in launches of at most
``PROBE_LANES`` lanes, so the lanes' outputs stay bounded whatever the image size.
"""

from __future__ import annotations

from collections.abc import Iterator

import drjit as dr
import mitsuba as mi

#: Most (point, probe) lanes per launch of a probe kernel (a spectrum, 12 bytes, per lane at most).
PROBE_LANES = 1 << 22


def probe_launches(n: int, P: int) -> Iterator[tuple[int, int]]:
    """(first point, point count) of the launches over n points with P probes each."""
    chunk = max(1, PROBE_LANES // P)
    for c0 in range(0, n, chunk):
        yield c0, min(chunk, n - c0)


def probe_lanes(P: int, w: int) -> tuple[mi.UInt32, mi.UInt32]:
    """(probe k, point j) of each of the P w lanes of a launch over w points (j counts from 0)."""
    lane = dr.arange(mi.UInt32, P * w)
    width = dr.opaque(mi.UInt32, w)
    k = lane // width
    return k, lane - k * width


def probe_rows(tp: type, values, P: int, w: int) -> list:
    """The P rows (one per probe, w points each) of a launch's evaluated lane ``values``."""
    base = dr.arange(mi.UInt32, w)
    return [dr.gather(tp, values, base + dr.opaque(mi.UInt32, p * w)) for p in range(P)]
