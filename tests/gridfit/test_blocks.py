"""The block-tridiagonal Cholesky (gridfit.blocks) and the solver's chord steps against
independent references: a dense inverse, and Gauss–Newton that factorises at every step."""

from __future__ import annotations

import numpy as np
import pytest

import gridfit.solver as solver
from gridfit.blocks import BlockTridiagonalCholesky, NotPositiveDefiniteError
from gridfit.solver import solve
from gridfit.synthetic import synthetic_delays
from tests.gridfit.test_solver import SIGMA_M


def _random_block_tridiagonal(sizes, seed=0):
    """A dense SPD matrix with block-tridiagonal structure, and its blocks."""
    rng = np.random.default_rng(seed)
    off = np.concatenate([[0], np.cumsum(sizes)])
    n = int(off[-1])
    A = rng.normal(size=(n, n))
    N = A @ A.T + n * np.eye(n)
    K = len(sizes)
    for i in range(K):
        for j in range(K):
            if abs(i - j) > 1:
                N[off[i] : off[i + 1], off[j] : off[j + 1]] = 0.0
    diag = [N[off[k] : off[k + 1], off[k] : off[k + 1]].copy() for k in range(K)]
    sub = [N[off[k + 1] : off[k + 2], off[k] : off[k + 1]].copy() for k in range(K - 1)]
    return N, diag, sub, off


def test_selected_inverse_matches_the_dense_inverse():
    N, diag, sub, off = _random_block_tridiagonal([7, 5, 12, 4, 9])
    fac = BlockTridiagonalCholesky.factor(diag, sub)
    Zd, Zs = fac.selected_inverse()
    Z = np.linalg.inv(N)
    for k in range(len(Zd)):
        np.testing.assert_allclose(Zd[k], Z[off[k] : off[k + 1], off[k] : off[k + 1]],
                                   rtol=0, atol=1e-12 * np.abs(Z).max())  # fmt: skip
    for k in range(len(Zs)):
        np.testing.assert_allclose(Zs[k], Z[off[k + 1] : off[k + 2], off[k] : off[k + 1]],
                                   rtol=0, atol=1e-12 * np.abs(Z).max())  # fmt: skip
    b = np.arange(N.shape[0], dtype=float)
    np.testing.assert_allclose(fac.solve(b), np.linalg.solve(N, b), rtol=1e-12)


def _assert_factor_and_inverse_match_dense(fac, N, off) -> list:
    """The block factor against numpy's dense Cholesky of N, and the selected inverse against
    numpy's dense inverse, block by block; returns the diagonal blocks of the inverse."""
    K = len(off) - 1
    L = np.zeros_like(N)
    for k in range(K):
        L[off[k] : off[k + 1], off[k] : off[k + 1]] = fac.diag[k]
        if k < K - 1:
            L[off[k + 1] : off[k + 2], off[k] : off[k + 1]] = fac.sub[k]
    np.testing.assert_allclose(L, np.linalg.cholesky(N), rtol=0, atol=1e-12 * np.sqrt(N.max()))
    Zd, Zs = fac.selected_inverse()
    Z = np.linalg.inv(N)
    tol = 1e-12 * np.abs(Z).max()
    for k in range(K):
        block = Z[off[k] : off[k + 1], off[k] : off[k + 1]]
        np.testing.assert_allclose(Zd[k], block, rtol=0, atol=tol)
    for k in range(K - 1):
        block = Z[off[k + 1] : off[k + 2], off[k] : off[k + 1]]
        np.testing.assert_allclose(Zs[k], block, rtol=0, atol=tol)
    return Zd


def test_large_blocks_match_the_dense_inverse_and_cholesky():
    """Blocks wider than the 256-column panel of the symmetric product, factorised in place."""
    N, diag, sub, off = _random_block_tridiagonal([300, 530, 270], seed=3)
    fac = BlockTridiagonalCholesky.factor(diag, sub, overwrite=True)
    Zd = _assert_factor_and_inverse_match_dense(fac, N, off)
    for D in Zd:
        assert np.array_equal(D, D.T)


def test_sub_blocks_with_leading_zero_columns_match_the_dense_inverse_and_cholesky():
    """The factor skips the leading zero columns of the sub-diagonal blocks (stars not coupled
    to the next block ordered first); the result is the same factor and inverse."""
    N, _, _, off = _random_block_tridiagonal([40, 300, 35, 60], seed=5)
    for k, c in enumerate([25, 290, 35]):  # block 2 is not coupled to block 3 at all
        N[off[k + 1] : off[k + 2], off[k] : off[k] + c] = 0.0
        N[off[k] : off[k] + c, off[k + 1] : off[k + 2]] = 0.0
    N += (1.0 - min(np.linalg.eigvalsh(N).min(), 0.0)) * np.eye(len(N))
    diag = [N[off[k] : off[k + 1], off[k] : off[k + 1]].copy() for k in range(4)]
    sub = [N[off[k + 1] : off[k + 2], off[k] : off[k + 1]].copy() for k in range(3)]
    fac = BlockTridiagonalCholesky.factor(diag, sub, overwrite=True)
    _assert_factor_and_inverse_match_dense(fac, N, off)
    b = np.sin(np.arange(len(N)))
    np.testing.assert_allclose(fac.solve(b), np.linalg.solve(N, b), rtol=1e-10)
    # Several right-hand sides at once (the bordered solve's layout), C and Fortran order.
    Bm = np.cos(np.outer(np.arange(len(N)), np.arange(1, 14)))
    ref = np.linalg.solve(N, Bm)
    for b_m in (Bm, np.asfortranarray(Bm)):
        np.testing.assert_allclose(fac.solve(b_m), ref, rtol=0, atol=1e-10 * np.abs(ref).max())
    assert fac.starts == [25, 290, 35]


def test_not_positive_definite_names_the_row():
    N, diag, sub, off = _random_block_tridiagonal([6, 8, 5], seed=4)
    diag[1][3, 3] = -1.0  # the leading minor of order 4 of block 1 fails
    with pytest.raises(NotPositiveDefiniteError) as exc:
        BlockTridiagonalCholesky.factor(diag, sub)
    assert exc.value.index == off[1] + 3


@pytest.mark.parametrize("excess_noise", [False, True])
def test_chord_steps_reach_the_solution_of_newton_steps(small, monkeypatch, excess_noise):
    """Reusing the factorisation changes how the iteration gets there, not where it ends."""
    delays, _ = synthetic_delays(small.obs_true, small.catalog_true, small.t_ref_s, SIGMA_M, 41)
    # Excess noise of 0.1 nm on top of the 0.35 nm the weights claim, so that the refit runs.
    rng = np.random.default_rng(5)
    delays["delay_m"] = delays["delay_m"] + (1e-10 if excess_noise else 0.0) * rng.normal(
        size=len(delays)
    )
    args = (delays, small.catalog_apriori, small.t_ref_s, small.obs_apriori)
    chord = solve(*args, excess_noise=excess_noise)
    assert "chord" in chord.extra["steps"]
    step = solver._step
    monkeypatch.setattr(solver, "_step", lambda pb, st, lin, t, F: step(pb, st, lin, t, None))
    newton = solve(*args, excess_noise=excess_noise)
    assert "chord" not in newton.extra["steps"]
    assert chord.success and newton.success
    dx = chord.params - newton.params
    dx[:, 0] *= np.cos(newton.params[:, 1])
    assert np.abs(dx).max() < 1e-3 * solver.UAS_RAD
    np.testing.assert_allclose(chord.formal_errors, newton.formal_errors, rtol=1e-7)
    np.testing.assert_allclose(chord.tile_formal_errors, newton.tile_formal_errors, rtol=1e-7)
    assert chord.excess_noise_m == pytest.approx(newton.excess_noise_m, rel=1e-4)
    if excess_noise:
        assert chord.excess_noise_m > 0.05e-9
