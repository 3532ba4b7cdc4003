"""One table of the random-number streams of a render, and the generators that use them.

Every random decision of a render is a function of (seed, stream tag): two stages never share a
stream, so changing how one stage draws leaves every other stage's numbers unchanged.
"""

from __future__ import annotations

from enum import IntEnum

import drjit as dr
import mitsuba as mi
import numpy as np


class Stream(IntEnum):
    """Stream tags (values are part of the output: changing one changes that stage's draws)."""

    DIRECT_VPLS = 1  # Cranley-Patterson rotation of the direct VPLs
    PARTICLES = 2  # particle paths; batch b uses PARTICLES + b (b < PARTICLE_BATCHES)
    VPL_SUBSET = 7  # numpy seed offset (default_rng(seed + 7)) of the uniform subset of indirect VPLs;
    #                 a different generator from the PCG32 particle streams, whose tags overlap 7
    SURVEY = 0x5C07  # film positions and delta bounces of the camera's survey (where the VPLs go)
    REGION = 0x2E61  # first bounces that find the camera region
    USEFULNESS = 0x05E1  # rows sampled for the VPL-usefulness diagnostic
    VPL_PILOT_ROWS = 0x9170  # pilot gather points of the importance-driven VPL selection
    VPL_IMPORTANCE = 0x1A3C  # its accept / reject coins and the uniform subset after them
    VPL_ALLOCATION = 0xA110  # seed of the pilot VPLs that split the budget into direct and indirect
    INITIAL_CLUSTERING = 0x1C
    REFINEMENT = 0x5B1
    COUNT_SKETCH = 0xC1A5
    MRCS_SPLIT = 0x3C
    SLICE_ROWS = 0x51CE
    MRCS_ROWS = 101  # numpy seed offset (default_rng(seed + 101)) of MRCS's stratified rows
    LIGHT_TREE = 0x11C7  # lightcuts' tree build (random split candidates)
    REFERENCE_PIXELS = 0x7E5F  # tiles of the exact reference on a pixel subset
    REFERENCE_BOOTSTRAP = 0xB007  # its bootstrap resamples
    GLOSSY_RESAMPLING = 0x6105  # glossy gather points' choice among their candidates in a cluster
    LOBE_SUBSET = 0x10BE  # first candidate of each lobe cone's stratified subset
    LOBE_RING = 0x121C  # coins of the pairs in the outer ring of a lobe cone
    LOBE_SAMPLE = 0x5A3C  # draws of a lobe cone's pairs by their proxy
    VPL_LOBE_SAMPLE = 0x5A3D  # the same for the gather points inside VPLs' emission cones
    LOBE_THIN = 0x7412  # coins of the candidates a lobe cone group keeps outside its inner cones


#: Particle batches per render (the streams PARTICLES .. PARTICLES + PARTICLE_BATCHES - 1).
PARTICLE_BATCHES = 16


def pcg32(seed: int, size: int, stream: int) -> mi.PCG32:
    """Independent PCG32 lanes: a different sequence per (seed, stream); the state is opaque, so no
    seed compiles new kernels."""
    state = (seed * 0x9E3779B97F4A7C15 + stream * 0xD1B54A32D192ED03) & 0xFFFFFFFFFFFFFFFF
    seq = dr.arange(mi.UInt64, size) + mi.UInt64(stream << 40)
    return mi.PCG32(size, initstate=dr.opaque(mi.UInt64, state), initseq=seq)


def pair_uniform(i: mi.UInt32, j: mi.UInt32, seed: int, stream: int) -> mi.Float:
    """A uniform number in [0, 1) per (i, j) pair, the same in every kernel that asks for it (a TEA
    hash of i and j keyed by (seed, stream); the key is opaque, so no seed compiles a new kernel)."""
    key = (int(seed) * 0x9E3779B1 + int(stream) * 0x85EBCA77) & 0xFFFFFFFF
    return mi.sample_tea_float32(i, j ^ dr.opaque(mi.UInt32, key), 4)


def numpy_rng(seed: int, stream: int, *extra: int) -> np.random.Generator:
    """A numpy generator for host-side draws of one stream."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int(stream), *extra])


#: Sobol' primitive polynomials and initial direction numbers (s, a, m_1 .. m_s) of dimensions 2-10,
#: from Joe and Kuo's new-joe-kuo-6.21201 table; dimension 1 is the van der Corput sequence.
_SOBOL_TABLE = ((1, 0, (1,)), (2, 1, (1, 3)), (3, 1, (1, 3, 1)), (3, 2, (1, 1, 1)), (4, 1, (1, 1, 3, 3)),
                (4, 4, (1, 3, 5, 13)), (5, 2, (1, 1, 5, 5, 17)), (5, 4, (1, 1, 5, 5, 5)),
                (5, 7, (1, 1, 7, 11, 19)))


def _sobol_directions() -> list[list[int]]:
    dirs = [[1 << (31 - k) for k in range(32)]]
    for s, a, m in _SOBOL_TABLE:
        v = [m[k] << (31 - k) for k in range(s)]
        for k in range(s, 32):
            x = v[k - s] ^ (v[k - s] >> s)
            for t in range(1, s):
                if (a >> (s - 1 - t)) & 1:
                    x ^= v[k - t]
            v.append(x)
        dirs.append(v)
    return dirs


SOBOL_DIRECTIONS = _sobol_directions()


def sobol(seed: int, stream: int, size: int, dims: int) -> list[mi.Float]:
    """The first ``size`` points of the ``dims``-dimensional Sobol' sequence (dims <= 10), each
    dimension with its own random digital shift (an XOR drawn from (seed, stream)): every point is
    uniform, so estimators stay unbiased, and the set is a randomised (t, s)-net prefix, stratified in
    every dimension and jointly."""
    if dims > len(SOBOL_DIRECTIONS):
        raise ValueError(f"sobol: at most {len(SOBOL_DIRECTIONS)} dimensions, got {dims}")
    shifts = numpy_rng(seed, stream, 0x50B).integers(0, 2**32, size=dims)
    index = dr.arange(mi.UInt32, size)
    out = []
    for d in range(dims):
        x = dr.opaque(mi.UInt32, int(shifts[d]), size)
        for b, v in enumerate(SOBOL_DIRECTIONS[d]):
            x = x ^ dr.select((index & (1 << b)) != 0, mi.UInt32(v), mi.UInt32(0))
        out.append(mi.Float(x >> 8) * (1.0 / (1 << 24)))
    return out
