"""Reproducible random streams (model §1, DESIGN decision 3).

Every random quantity is drawn from a stream keyed by (run seed, purpose, keys...), built with
numpy's SeedSequence and the PCG64DXSM generator, so the same seed gives the same
numbers whatever the batch size, the number of workers or the order of work.  In: a seed, a
purpose name and integer keys (tile id, observation id, ...).  Out: ``numpy.random.Generator``.
"""

from __future__ import annotations

import zlib

import numpy as np

__all__ = ["purpose_code", "stream", "seed_sequence"]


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
