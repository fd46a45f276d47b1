"""Keyed random streams (fullsim.mission.rng): the many-key constructor against numpy's own
SeedSequence and PCG64DXSM, key by key."""

from __future__ import annotations

import numpy as np

from fullsim.mission.rng import seed_sequence, stream, streams


def test_streams_give_the_numbers_of_stream_key_by_key():
    keys = np.concatenate([[0, 1, 2, 2**31, 2**32 - 1], np.arange(7, 30_000, 997)])
    for seed in (0, 1, 2**32 - 1):
        for k, g in zip(keys, streams(seed, "gridfit.synthetic", keys), strict=True):
            ref = stream(seed, "gridfit.synthetic", int(k))
            np.testing.assert_array_equal(g.normal(size=9), ref.normal(size=9))
            np.testing.assert_array_equal(g.integers(0, 2**62, 3), ref.integers(0, 2**62, 3))


def test_streams_state_is_that_of_numpys_seeding():
    keys = np.array([3, 12_345])
    for k, g in zip(keys, streams(5, "catalog.truth", keys), strict=True):
        ref = np.random.PCG64DXSM(seed_sequence(5, "catalog.truth", int(k))).state
        assert g.bit_generator.state == ref


def test_streams_outside_one_word_fall_back_to_stream():
    for seed, keys in ((1, [2**32, 5]), (2**40, [0, 1])):
        got = [g.normal(size=3) for g in streams(seed, "x", keys)]
        want = [stream(seed, "x", k).normal(size=3) for k in keys]
        np.testing.assert_array_equal(np.array(got), np.array(want))
    assert list(streams(1, "x", [])) == []


def test_streams_are_independent_objects():
    """Each key has its own generator: drawing from one leaves the others where they were."""
    keys = [4, 9, 4]
    gens = streams(11, "white.gauge", keys)
    assert len({id(g) for g in gens}) == 3
    first = gens[0].standard_normal(6)
    np.testing.assert_array_equal(gens[2].standard_normal(6), first)  # same key, fresh
    np.testing.assert_array_equal(gens[1].standard_normal(6),
                                  stream(11, "white.gauge", 9).standard_normal(6))  # fmt: skip
