"""Small Dr.Jit helpers shared by the clustering stages: conversions, the reduced matrix's shape
check, keyed random numbers, row loops and chunk plans for segment reductions."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.core.color import REFINEMENT_WEIGHTS
from lightslice_mi.core.rng import Stream
from lightslice_mi.errors import LightsliceError

#: Local row loops with at most this many rows are unrolled in Python (one fused kernel).
UNROLL_ROWS = 16
#: Entries per lane of the chunked segment reductions.
CHUNK = 32


def check_reduced(R) -> tuple[int, int]:
    """(r, n) of a reduced matrix: an ``mi.TensorXf`` of shape (r, n, C), C = 1 (luminance) or 3 (RGB)."""
    if not isinstance(R, mi.TensorXf):
        raise LightsliceError(
            f"clustering: R must be an mi.TensorXf of shape (r, n, 1 or 3), got {type(R).__name__}")
    if len(R.shape) != 3 or R.shape[2] not in (1, 3):
        raise LightsliceError(f"clustering: R must have shape (r, n, 1 or 3), got {tuple(R.shape)}")
    r, n, c = int(R.shape[0]), int(R.shape[1]), int(R.shape[2])
    if r < 1 or n < 1:
        raise LightsliceError(f"clustering: R must have r >= 1 rows and n >= 1 columns, got {tuple(R.shape)}")
    if r * n * c >= 2**32:
        raise LightsliceError(
            f"clustering: R with {r} x {n} x {c} entries exceeds 32-bit indexing; use fewer rows")
    return r, n


def channels(R: mi.TensorXf) -> int:
    """C of a reduced matrix of shape (r, n, C): 1 (luminance) or 3 (RGB)."""
    return int(R.shape[2])


def u32(a) -> mi.UInt32:
    return mi.UInt32(np.ascontiguousarray(a, dtype=np.uint32))


def f32(a) -> mi.Float:
    return mi.Float(np.ascontiguousarray(a, dtype=np.float32))


def f64(a) -> mi.Float64:
    return mi.Float64(np.ascontiguousarray(a, dtype=np.float64))


def luminance_at(R_arr: mi.Float, base: mi.UInt32, active: mi.Bool | bool = True) -> mi.Float:
    """Rec. 709 luminance of the RGB element of R stored at ``base`` (its red channel)."""
    y = mi.Float(0.0)
    for c in range(3):
        y = dr.fma(dr.gather(mi.Float, R_arr, base + c, active), float(REFINEMENT_WEIGHTS[c]), y)
    return y


def to_np(x) -> np.ndarray:
    return np.asarray(x.numpy())


def count_into(target: mi.UInt32, index: mi.UInt32, active: mi.Bool | bool = True) -> None:
    """target[index] += 1 for every active lane. Integer sums do not depend on the order, so the
    reduction runs in Dr.Jit's ``Direct`` mode: its default for small targets (``Expand``) writes
    the target's size into the kernel, and every size would compile a kernel of its own."""
    dr.scatter_reduce(dr.ReduceOp.Add, target, mi.UInt32(1), index, active, mode=dr.ReduceMode.Direct)


def splitmix64(x: mi.UInt64) -> mi.UInt64:
    """splitmix64 finaliser: a counter-based hash, so random numbers are keyed, not sequential."""
    x = mi.UInt64(x) + mi.UInt64(0x9E3779B97F4A7C15)
    x = (x ^ (x >> 30)) * mi.UInt64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> 27)) * mi.UInt64(0x94D049BB133111EB)
    return x ^ (x >> 31)


def stream_key(seed: int, stream: Stream) -> int:
    """The 64-bit salt of a (seed, stream) pair for the keyed generators below."""
    seq = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(stream)])
    return int(seq.generate_state(1, np.uint64)[0])


def uniform64(key: mi.UInt64, seed: int) -> mi.Float64:
    """Uniform [0, 1) double from a 64-bit key and a seed (the representatives' stream)."""
    h = splitmix64(mi.UInt64(key) ^ dr.opaque(mi.UInt64, stream_key(seed, Stream.COUNT_SKETCH)))
    return mi.Float64(h >> 11) * (1.0 / 9007199254740992.0)


def uniform32(key: mi.UInt64, salt: int) -> mi.Float:
    """Uniform [0, 1) float from a 64-bit key and a :func:`stream_key` salt."""
    h = splitmix64(mi.UInt64(key) ^ dr.opaque(mi.UInt64, salt))  # opaque: one kernel for every seed
    return mi.Float(mi.UInt32(h >> 40)) * (1.0 / 16777216.0)


def for_rows(nr: int, state: tuple, body):
    """Run ``state = body(k, *state)`` for local rows k = 0..nr-1 (unrolled when small, else a loop)."""
    if nr <= UNROLL_ROWS:
        for k in range(nr):
            state = body(mi.UInt32(k), *state)
        return state

    def cond(k, *st):
        return k < nr

    def bd(k, *st):
        return (k + 1, *body(k, *st))

    out = dr.while_loop((mi.UInt32(0), *state), cond, bd)
    return tuple(out[1:])


def chunk_plan(counts: np.ndarray, ch: int):
    """Cut consecutive groups of ``counts`` entries into chunks of <= ``ch``.

    Returns (group, start, length) per chunk; start is the global offset of the chunk's first entry.
    Empty groups have no chunk. O(#chunks) numpy bookkeeping.
    """
    counts = np.asarray(counts, np.int64)
    nch = (counts + ch - 1) // ch
    grp = np.repeat(np.arange(len(counts)), nch)
    first = np.concatenate([[0], np.cumsum(nch)[:-1]])
    k = np.arange(int(nch.sum())) - np.repeat(first, nch)
    off = np.concatenate([[0], np.cumsum(counts)[:-1]])
    start = off[grp] + k * ch
    return grp, start, np.minimum(ch, counts[grp] - k * ch)
