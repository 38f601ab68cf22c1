"""Counter-based random numbers shared bit for bit by every backend.

Each agent decision draws from ``hash(key(world, episode), step * K + agent)``: a pure function of
integers, so a world's trajectory depends only on the run seed, its own world index, its episode and
step counters, never on the batch it runs in, the chunking of steps, the device or the backend.
That makes resume exact (the counters are the state) and lets the numba kernel and the torch
reference be compared step for step. All arithmetic is on 32-bit values held in int64, with
multipliers below 2**31 so that no product overflows int64 (on CPU and CUDA alike).
"""

from __future__ import annotations

import torch

MASK32 = 0xFFFFFFFF
_M = 0x45D9F3B  # the multiplier of a well-known 32-bit integer hash (< 2**31)
GOLDEN = 0x9E3779B9
U24 = 1 << 24


def mix32(x):
    """Bijective 32-bit mixer; ``x`` is an int or an int64 tensor holding values in [0, 2**32)."""
    x = x ^ (x >> 16)
    x = (x * _M) & MASK32
    x = x ^ (x >> 16)
    x = (x * _M) & MASK32
    x = x ^ (x >> 16)
    return x


def world_key(seed: int, world):
    """Key of world ``world`` (int or tensor) under run seed ``seed``."""
    return mix32(mix32(int(seed) & MASK32) ^ world)


def episode_key(wkey, episode):
    return mix32(wkey ^ mix32((episode + GOLDEN) & MASK32))


def draws(ekey, counter):
    """Two independent 24-bit integers ``(u, v)`` for draw ``counter`` of an episode."""
    h1 = mix32(ekey ^ (counter & MASK32))
    h2 = mix32(h1 ^ GOLDEN)
    return h1 >> 8, h2 >> 8


def pick(v, n):
    """Uniform index in [0, n) from a 24-bit draw, exact in integer arithmetic."""
    return (v * n) >> 24


def eps_thresholds(eps: torch.Tensor) -> torch.Tensor:
    """Explore iff ``u < threshold``; ``threshold = floor(eps * 2**24)`` (float64 on the host)."""
    return torch.floor(eps.double() * U24).long()


_TWINS = None


def numba_twins():
    """``(mix, draws)``: :func:`mix32` and :func:`draws` compiled by numba for scalar kernels (the
    same integer arithmetic; every numba kernel draws through these). numba is imported on the
    first call, so importing this module stays cheap."""
    global _TWINS
    if _TWINS is None:
        from numba import njit

        mix = njit(inline="always")(mix32)

        @njit(inline="always")
        def draws_nb(ekey, counter):
            h1 = mix(ekey ^ (counter & MASK32))
            h2 = mix(h1 ^ GOLDEN)
            return h1 >> 8, h2 >> 8

        _TWINS = (mix, draws_nb)
    return _TWINS
