"""Reproducible random streams (model §1, DESIGN decision 3).

Every random quantity is drawn from a stream keyed by (run seed, purpose, keys...), built with
numpy's SeedSequence and the PCG64DXSM generator, so the same seed gives the same
numbers whatever the batch size, the number of workers or the order of work.  In: a seed, a
purpose name and integer keys (tile id, observation id, ...).  Out: ``numpy.random.Generator``.
"""

from __future__ import annotations

import zlib

import numpy as np
from numpy.random.bit_generator import ISeedSequence

__all__ = ["purpose_code", "stream", "seed_sequence", "streams"]


def purpose_code(purpose: str) -> int:
    """Stable 32-bit code of a purpose name (CRC-32; Python's ``hash`` is salted per process)."""
    return zlib.crc32(purpose.encode("utf-8"))


def seed_sequence(seed: int, purpose: str, *keys: int) -> np.random.SeedSequence:
    """The SeedSequence of one stream: entropy = run seed, spawn key = (purpose, keys...)."""
    return np.random.SeedSequence(
        entropy=int(seed), spawn_key=(purpose_code(purpose), *(int(k) for k in keys))
    )


def stream(seed: int, purpose: str, *keys: int) -> np.random.Generator:
    """A generator for one (seed, purpose, keys...) stream.

    Parameters
    ----------
    seed : int
        The run seed.
    purpose : str
        What the numbers are for (``"catalog.truth"``, ``"gauge.white"``, ...).
    *keys : int
        Further keys, e.g. tile id and observation id.
    """
    return np.random.Generator(np.random.PCG64DXSM(seed_sequence(seed, purpose, *keys)))


# numpy's SeedSequence hash constants (numpy/random/bit_generator.pyx), for :func:`streams`.
_INIT_A, _MULT_A, _INIT_B, _MULT_B = 0x43B0D7E5, 0x931E8875, 0x8B51F9DD, 0x58F38DED
_MIX_L, _MIX_R = 0xCA01F9DD, 0x4973F715


def _seed_words(seed: int, code: int, keys: np.ndarray) -> np.ndarray:
    """``seed_sequence(seed, purpose, key).generate_state(4, uint64)`` for many keys at once.

    numpy's SeedSequence algorithm (entropy padded to the pool of four words, then the spawn
    key words), vectorised over the keys; valid for a seed and keys in [0, 2³²), one 32-bit
    word each.  Returns ``[len(keys), 4]`` uint64.
    """
    u32 = np.uint32
    n = len(keys)
    entropy = [np.full(n, seed, u32)] + [np.zeros(n, u32)] * 3
    entropy += [np.full(n, code, u32), keys.astype(u32)]
    hash_a = _INIT_A

    def hashmix(v):
        nonlocal hash_a
        v = v ^ u32(hash_a)
        hash_a = (hash_a * _MULT_A) & 0xFFFFFFFF
        v = v * u32(hash_a)
        return v ^ (v >> u32(16))

    def mix(x, y):
        r = u32(_MIX_L) * x - u32(_MIX_R) * y
        return r ^ (r >> u32(16))

    pool = [hashmix(entropy[i]) for i in range(4)]
    for src in range(4):
        for dst in range(4):
            if src != dst:
                pool[dst] = mix(pool[dst], hashmix(pool[src]))
    for src in range(4, len(entropy)):
        for dst in range(4):
            pool[dst] = mix(pool[dst], hashmix(entropy[src]))
    hash_b = _INIT_B
    words = []
    for i in range(8):
        v = pool[i % 4] ^ u32(hash_b)
        hash_b = (hash_b * _MULT_B) & 0xFFFFFFFF
        v = v * u32(hash_b)
        words.append(v ^ (v >> u32(16)))
    little = np.ascontiguousarray(np.stack(words, axis=1).astype("<u4"))
    return little.view("<u8").astype(np.uint64)


class _SeedWords(ISeedSequence):
    """A seed sequence whose state is already known: the four words of a :func:`seed_sequence`
    computed by :func:`_seed_words`.  PCG64DXSM asks its seed for exactly those
    (``generate_state(4, uint64)``), so a generator built on it is the one :func:`stream` builds,
    without SeedSequence's own hashing (most of the ~60 µs of :func:`stream`)."""

    __slots__ = ("words",)

    def __init__(self, words: np.ndarray):
        self.words = words

    def generate_state(self, n_words: int, dtype=np.uint32) -> np.ndarray:
        if n_words != 4 or np.dtype(dtype) != np.uint64:
            raise ValueError(f"only PCG64DXSM's 4 uint64 words are held, not {n_words} {dtype}")
        return self.words.copy()


def streams(seed: int, purpose: str, keys) -> list[np.random.Generator]:
    """The streams ``stream(seed, purpose, key)`` of many keys.

    The same numbers as :func:`stream` key by key, about ten times faster for many keys: the
    seed sequences are hashed for all keys at once (:func:`_seed_words`) and each generator is
    seeded with its words through numpy's seed-sequence protocol (:class:`_SeedWords`).

    Parameters
    ----------
    seed : int
        The run seed.
    purpose : str
        What the numbers are for.
    keys : sequence of int
        One further key per stream.

    Returns
    -------
    list of numpy.random.Generator
        One independent generator per key, in the order of ``keys``.  (Seeds or keys outside
        [0, 2³²) are served by :func:`stream`.)
    """
    keys = np.asarray(keys, dtype=np.int64)
    if len(keys) == 0:
        return []
    if not (0 <= int(seed) < 2**32 and keys.min() >= 0 and keys.max() < 2**32):
        return [stream(seed, purpose, int(k)) for k in keys]
    words = _seed_words(int(seed), purpose_code(purpose), keys)
    return [np.random.Generator(np.random.PCG64DXSM(_SeedWords(w))) for w in words]
