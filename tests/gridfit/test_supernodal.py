"""The supernodal Cholesky and nested-dissection order (gridfit.supernodal) and the solver's
chord steps against independent references: numpy's dense Cholesky, solve and inverse, the
graph itself, and Gauss–Newton that factorises at every step."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

import gridfit.solver as solver
from gridfit.solver import solve
from gridfit.supernodal import (
    NotPositiveDefiniteError,
    SupernodalCholesky,
    Supernodes,
    graph_supernodes,
    nested_dissection,
)
from gridfit.synthetic import synthetic_delays
from tests.gridfit.test_solver import SIGMA_M


def _sky_graph(n, radius_rad, seed):
    """Points on the sphere linked within ``radius_rad``: a small co-observation graph."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    return sp.csr_matrix((u @ u.T > np.cos(radius_rad)).astype(float))


def _spd_on_graph(adj, order, width, seed):
    """A dense SPD matrix (new order) with nonzeros only where the graph couples unknowns."""
    rng = np.random.default_rng(seed)
    pattern = np.kron(adj[order][:, order].toarray() > 0, np.ones((width, width)))
    X = rng.normal(size=pattern.shape) * pattern
    N = (X + X.T) * pattern
    # Diagonal dominance makes it SPD without filling the pattern in.
    return N + (np.abs(N).sum(axis=1).max() + 1.0) * np.eye(len(N))


def _blocks(N, sn):
    return [N[np.ix_(sn.index[k], np.arange(sn.first[k], sn.first[k + 1]))].copy()
            for k in range(len(sn.parent))]  # fmt: skip


@pytest.mark.parametrize(("n", "radius", "leaf", "width"), [(600, 0.2, 20, 3), (300, 0.45, 25, 5)])
def test_factor_solve_and_selected_inverse_match_dense_numpy(n, radius, leaf, width):
    """Many small supernodes (the first), and fronts wider than the symmetric product's
    256-column panel (the second: separators of ~60 stars × 5 unknowns)."""
    adj = _sky_graph(n, radius, seed=n)
    order, node_start, parent = nested_dissection(adj, leaf_size=leaf)
    sn = graph_supernodes(adj, order, node_start, parent, width)
    assert len(parent) > 5
    N = _spd_on_graph(adj, order, width, seed=1)
    fac = SupernodalCholesky.factor(sn, _blocks(N, sn), overwrite=True)
    L = np.zeros_like(N)
    for k in range(len(parent)):
        own = np.arange(sn.first[k], sn.first[k + 1])
        L[np.ix_(own, own)] = fac.L11[k]
        L[np.ix_(sn.below[k], own)] = fac.L21[k]
    np.testing.assert_allclose(L, np.linalg.cholesky(N), rtol=0, atol=1e-13 * np.sqrt(N.max()))
    rng = np.random.default_rng(2)
    B = rng.normal(size=(len(N), 7))
    ref = np.linalg.solve(N, B)
    for b in (B, np.asfortranarray(B)):
        np.testing.assert_allclose(fac.solve(b), ref, rtol=0, atol=1e-13 * np.abs(ref).max())
    tol = 1e-13 * np.abs(ref).max()
    np.testing.assert_allclose(fac.solve(B[:, 0]), ref[:, 0], rtol=0, atol=tol)
    Z = fac.selected_inverse()
    Ninv = np.linalg.inv(N)
    for k in range(len(parent)):
        own = np.arange(sn.first[k], sn.first[k + 1])
        np.testing.assert_allclose(Z[k], Ninv[np.ix_(sn.index[k], own)], rtol=0,
                                   atol=1e-13 * np.abs(Ninv).max())  # fmt: skip
        s = len(own)
        assert np.array_equal(Z[k][:s], Z[k][:s].T)
    assert fac.log_det() == pytest.approx(np.linalg.slogdet(N)[1], rel=1e-12)


def test_nested_dissection_separates_the_graph():
    """Every link joins a supernode to itself or to an ancestor (so eliminating a subtree never
    couples it to a sibling's), the order is a permutation, the same twice, and the factor
    costs a fraction of the dense one."""
    adj = _sky_graph(800, 0.15, seed=3)
    order, node_start, parent = nested_dissection(adj, leaf_size=30, balance=0.25)
    assert np.array_equal(np.sort(order), np.arange(800))
    again = nested_dissection(adj, leaf_size=30, balance=0.25)
    for a, b in zip((order, node_start, parent), again, strict=True):
        assert np.array_equal(a, b)
    assert np.all((parent > np.arange(len(parent))) | (parent == -1))
    inv = np.empty(800, dtype=np.int64)
    inv[order] = np.arange(800)
    node = np.searchsorted(node_start, np.arange(800), side="right") - 1
    coo = adj.tocoo()
    lo = np.minimum(inv[coo.row], inv[coo.col])
    hi = np.maximum(inv[coo.row], inv[coo.col])
    for a, b in zip(node[lo], node[hi], strict=True):
        while a != b and a != -1:
            a = parent[a]
        assert a == b, "a link between two supernodes neither of which is above the other"
    fac_flops, _ = graph_supernodes(adj, order, node_start, parent).flops()
    assert fac_flops < 0.1 * 800**3 / 3


def test_structure_that_is_not_closed_is_refused():
    with pytest.raises(ValueError, match="not in supernode"):
        # Supernode 0's row 3 is below supernode 1, whose own rows are 2 only and which has
        # nothing below.
        Supernodes(np.array([0, 2, 3, 4]), np.array([1, 2, -1]), [np.array([2, 3]), [], []])
    with pytest.raises(ValueError, match="parent"):
        Supernodes(np.array([0, 2, 4]), np.array([-1, -1]), [np.array([2]), []])


def test_bad_structures_and_settings_are_refused_by_name():
    with pytest.raises(ValueError, match="first"):
        Supernodes(np.array([1, 2, 4]), np.array([1, -1]), [np.array([2]), []])
    with pytest.raises(ValueError, match="parent"):
        Supernodes(np.array([0, 2, 4]), np.array([5, -1]), [[], []])
    with pytest.raises(ValueError, match="integers"):
        Supernodes(np.array([0, 2, 4]), np.array([1, -1]), [np.array([2.7]), []])
    with pytest.raises(ValueError, match="past the matrix"):
        Supernodes(np.array([0, 2, 4]), np.array([1, -1]), [np.array([2, 4]), []])
    with pytest.raises(ValueError, match="balance"):
        nested_dissection(_sky_graph(50, 0.5, seed=1), balance=0.01)
    below = [np.array([2, 3]), []]
    Supernodes(np.array([0, 2, 4]), np.array([1, -1]), below)
    assert isinstance(below[1], list)  # the caller's list is not rewritten


def test_one_triangle_of_the_adjacency_gives_the_same_order_and_structure():
    adj = _sky_graph(300, 0.3, seed=6)
    order, node_start, parent = nested_dissection(adj, leaf_size=20)
    upper = sp.triu(adj).tocsr()
    again = nested_dissection(upper, leaf_size=20)
    for x, y in zip((order, node_start, parent), again, strict=True):
        assert np.array_equal(x, y)
    full = graph_supernodes(adj, order, node_start, parent, width=2)
    half = graph_supernodes(upper, order, node_start, parent, width=2)
    for x, y in zip(full.below, half.below, strict=True):
        assert np.array_equal(x, y)


def test_not_positive_definite_names_the_row():
    adj = _sky_graph(200, 0.3, seed=4)
    order, node_start, parent = nested_dissection(adj, leaf_size=20)
    sn = graph_supernodes(adj, order, node_start, parent, width=2)
    N = _spd_on_graph(adj, order, 2, seed=5)
    k = len(parent) // 2
    row = int(sn.first[k]) + 1
    N[row, row] = -1.0  # its leading minor fails once the row is reached
    with pytest.raises(NotPositiveDefiniteError) as exc:
        SupernodalCholesky.factor(sn, _blocks(N, sn))
    assert exc.value.index == row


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


def test_a_network_cut_too_fine_for_the_gauge_patch_gets_larger_leaves(small, monkeypatch):
    """Leaves of 2 stars and a patch of at least 100: the order is redone with larger leaves
    until one supernode has 100 stars, and the solution is the default one's."""
    delays, _ = synthetic_delays(small.obs_true, small.catalog_true, small.t_ref_s, SIGMA_M, 41)
    args = (delays, small.catalog_apriori, small.t_ref_s, small.obs_apriori)
    ref = solve(*args, excess_noise=False)
    monkeypatch.setattr(solver, "LEAF_STARS", 2)
    monkeypatch.setattr(solver, "SEPARATOR_BALANCE", 0.1)
    monkeypatch.setattr(solver, "MIN_PATCH_STARS", 100)
    calls = []
    nd = solver.nested_dissection
    monkeypatch.setattr(
        solver, "nested_dissection", lambda a, leaf, b: calls.append(leaf) or nd(a, leaf, b)
    )
    sol = solve(*args, excess_noise=False)
    assert len(calls) > 1 and calls == [2 * 2**i for i in range(len(calls))]
    assert sol.condition["max_supernode_params"] >= 5 * 100
    dx = sol.params - ref.params
    dx[:, 0] *= np.cos(ref.params[:, 1])
    assert np.abs(dx).max() < 1e-3 * solver.UAS_RAD
    np.testing.assert_allclose(sol.formal_errors, ref.formal_errors, rtol=1e-8)
