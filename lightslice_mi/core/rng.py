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
    REGION = 0x2E61  # first bounces that find the camera region
    USEFULNESS = 0x05E1  # rows sampled for the VPL-usefulness diagnostic
    VPL_PILOT_ROWS = 0x9170  # pilot gather points of the importance-driven VPL selection
    VPL_IMPORTANCE = 0x1A3C  # its accept / reject coins and the uniform subset after them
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


#: Particle batches per render (the streams PARTICLES .. PARTICLES + PARTICLE_BATCHES - 1).
PARTICLE_BATCHES = 16


def pcg32(seed: int, size: int, stream: int) -> mi.PCG32:
    """Independent PCG32 lanes: a different sequence per (seed, stream)."""
    state = (seed * 0x9E3779B97F4A7C15 + stream * 0xD1B54A32D192ED03) & 0xFFFFFFFFFFFFFFFF
    seq = dr.arange(mi.UInt64, size) + mi.UInt64(stream << 40)
    return mi.PCG32(size, initstate=mi.UInt64(state), initseq=seq)


def numpy_rng(seed: int, stream: int, *extra: int) -> np.random.Generator:
    """A numpy generator for host-side draws of one stream."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int(stream), *extra])
