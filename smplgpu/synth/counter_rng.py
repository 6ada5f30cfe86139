"""A counter-based generator: every random number of a synthetic sample is a hash of
(seed, global sample index, draw number), so a sample never depends on the batch it
ran in, on how a run was split or resumed, nor (beyond float rounding) on the
backend. The same function is written in OpenCL C (kernels/synth.cl) and Warp
(kernels/warp_synth.py); their 32-bit outputs are bit-identical to these.

    h = mix(draw + GOLDEN); h = mix(h ^ index_lo); h = mix(h ^ index_hi)
    h = mix(h ^ seed_hi);   h = mix(h ^ seed_lo)

mix is Wellons' lowbias32, a bijection of 32-bit words, so for one seed and draw,
samples of one 2**32 block never share a value. Uniform floats take the top 24 bits,
(h >> 8) / 2**24 in [0, 1): exact in float32, the same number on every backend."""
from __future__ import annotations

import numpy as np

GOLDEN = 0x9E3779B9  # the draw number's offset: mix(0) is 0
MIX = (0x7FEB352D, 0x846CA68B)  # lowbias32's multipliers
UNIT = 2.0 ** -24  # of the top 24 bits

# Draw numbers of one sample. A normal takes two uniforms (Box-Muller: draw, draw + 1).
DRAWS = {
    "gender": 0, "frame": 1, "yaw": 2, "x": 3, "z": 4,  # body and placement
    "focal": 5, "cx": 6, "cy": 7, "fill": 8, "azimuth": 9, "elevation": 10,  # camera
    "look": 11,  # three normals: 11..16, the jitter of the point the camera looks at
    "betas": 32,  # a normal per component: 32 + 2 s
}
# Draws keyed by a shard's index instead of a sample's: its choice of motion files
# (draw FILES + file number), apart from every sample draw.
FILES = 1 << 31


def mix32(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.uint32)
    with np.errstate(over="ignore"):  # products wrap modulo 2**32, as in C (scalars warn)
        x = x ^ (x >> np.uint32(16))
        x = x * np.uint32(MIX[0])
        x = x ^ (x >> np.uint32(15))
        x = x * np.uint32(MIX[1])
    return x ^ (x >> np.uint32(16))


def split64(value) -> tuple[np.ndarray, np.ndarray]:
    """A non-negative integer (or int64 array) as (low, high) 32-bit words."""
    value = np.asarray(value, np.uint64)
    return (value & np.uint64(0xFFFFFFFF)).astype(np.uint32), (value >> np.uint64(32)).astype(np.uint32)


def bits(seed: int, index, draw) -> np.ndarray:
    """The 32-bit hash of (seed, index, draw); index and draw broadcast."""
    seed_lo, seed_hi = split64(seed)
    index_lo, index_hi = split64(index)
    h = mix32((np.asarray(draw, np.uint64) + np.uint64(GOLDEN)).astype(np.uint32))
    for word in (index_lo, index_hi, seed_hi, seed_lo):
        h = mix32(h ^ word)
    return h


def uniform(seed, index, draw, low=0.0, high=1.0) -> np.ndarray:
    """Uniform in [low, high), float64 (the kernels compute the same in float32)."""
    return low + (high - low) * ((bits(seed, index, draw) >> np.uint32(8)) * UNIT)


def normal(seed, index, draw) -> np.ndarray:
    """Standard normal from draws (draw, draw + 1) by Box-Muller; the first uniform in
    (0, 1] so its logarithm is finite."""
    u1 = ((bits(seed, index, draw) >> np.uint32(8)) + 1.0) * UNIT
    u2 = (bits(seed, index, np.asarray(draw) + 1) >> np.uint32(8)) * UNIT
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)


def below(seed, index, draw, n: int) -> np.ndarray:
    """Integers in [0, n): the hash modulo n (bias below n / 2**32), int64."""
    return (bits(seed, index, draw) % np.uint32(n)).astype(np.int64)


def opencl_options() -> list[str]:
    """The draw layout as -D options for kernels/synth.cl."""
    return [f"-DDRAW_{name.upper()}={value}u" for name, value in DRAWS.items()]
