"""Grid solution (model §13), linear algebra of the reduced star system: supernodal Cholesky.

In: a sparse symmetric positive-definite matrix given as the column blocks of its supernodes in
a nested-dissection order (:func:`nested_dissection`, :class:`Supernodes`).  Out: its Cholesky
factor (multifrontal), solves with it, and its *selected inverse* — the entries of the inverse
on the factor's pattern, which hold every covariance the formal errors need — all dense-block
LAPACK/BLAS work.

Why nested dissection: after the tile parameters are eliminated, two stars are coupled only if
some tile observed both.  A set of stars that separates the co-observation graph in two (a ring
of stars on the sky, found as one breadth-first level) is ordered last; both halves are
dissected again, down to leaves of a few dozen stars.  Eliminating the halves then never
couples them, so the factor's fill stays inside each supernode's column and the separators
above it.  At the nominal scale (3000 stars) this needs ~8 GFLOP per factorisation and
~15 GFLOP for the selected inverse, against ~37 and ~74 for the block-tridiagonal order of
breadth-first rings over the whole sky, whose widest ring is as wide as the top separator but
is coupled to the next ring in full.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg.blas import dsyrk, dtrmm, dtrsm
from scipy.linalg.lapack import dlauum, dpotrf, dtrtri
from scipy.sparse.csgraph import connected_components, shortest_path

__all__ = [
    "NotPositiveDefiniteError",
    "Supernodes",
    "SupernodalCholesky",
    "nested_dissection",
    "graph_supernodes",
]


class NotPositiveDefiniteError(np.linalg.LinAlgError):
    """The matrix is not (numerically) positive definite; ``index`` is the failing row."""

    def __init__(self, message: str, index: int):
        super().__init__(message)
        self.index = index


def nested_dissection(
    adj, leaf_size: int = 50, balance: float = 0.25
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A nested-dissection order of a graph, as supernodes in postorder.

    Parameters
    ----------
    adj : scipy.sparse matrix [n, n]
        Adjacency (its pattern is symmetrised: one triangle is enough; the diagonal is
        ignored).
    leaf_size : int
        Vertex sets of at most this many are not dissected further (dense leaves).
    balance : float
        Each separator is the smallest breadth-first level (from a pseudo-peripheral vertex of
        the set) that leaves at least this fraction of the set on either side, in
        [0.05, 0.5]: each level of the tree then keeps at most 1 − balance of its set, so the
        recursion is at most ~log(n) / balance deep (~200 for a million vertices at 0.05).

    Returns
    -------
    order : ndarray[n]
        ``order[new] = old``.
    node_start : ndarray[K + 1]
        Supernode k is the vertices ``node_start[k]:node_start[k + 1]`` of the new order.
    parent : ndarray[K]
        Parent supernode (always > k), −1 for a root: the last supernode, and one per further
        connected piece of the graph.

    Notes
    -----
    Combinatorial and deterministic (breadth-first searches and connected components only):
    the same graph gives the same order on every machine.  A breadth-first level separates
    the levels before it from those after it, so the two sides never touch; the parts left
    after removing a separator may fall into several connected pieces, each dissected on its
    own under the same separator.
    """
    if not 0.05 <= balance <= 0.5:
        raise ValueError(f"balance = {balance}: must be in [0.05, 0.5]")
    adj = _symmetric(adj)
    n = adj.shape[0]
    nodes: list = []  # [vertices (old indices), parent index or -1], postorder

    def dissect(vs: np.ndarray) -> int:
        sep = _separator(adj, vs, leaf_size, balance)
        if sep is None:
            # A leaf's own order does not matter (no supernode below it); a separator's
            # does: its children's Schur complements land in it.
            nodes.append([vs, -1])
            return len(nodes) - 1
        rest = vs[~sep]
        sub = adj[rest][:, rest]
        n_c, lab = connected_components(sub, directed=False)
        kids = [dissect(rest[lab == c]) for c in range(n_c)]
        nodes.append([_chain_order(adj, vs[sep]), -1])
        me = len(nodes) - 1
        for c in kids:
            nodes[c][1] = me
        return me

    n_c, lab = connected_components(adj, directed=False) if n else (0, None)
    for c in range(n_c):  # each connected piece is a tree of its own
        dissect(np.flatnonzero(lab == c))
    order = np.concatenate([v for v, _ in nodes]) if nodes else np.zeros(0, dtype=np.int64)
    node_start = np.concatenate([[0], np.cumsum([len(v) for v, _ in nodes])]).astype(np.int64)
    parent = np.array([p for _, p in nodes], dtype=np.int64)
    return order.astype(np.int64), node_start, parent


def graph_supernodes(adj, order, node_start, parent, width: int = 1) -> Supernodes:
    """The factor's structure of a matrix with ``width`` unknowns per vertex of a graph.

    Parameters
    ----------
    adj : scipy.sparse matrix [n, n]
        The graph (old vertex numbers): unknowns of two vertices are coupled iff they are
        linked (or the same vertex); the pattern is symmetrised.
    order, node_start, parent
        A nested-dissection order from :func:`nested_dissection`.
    width : int
        Unknowns per vertex, numbered ``width * v + c`` in the new vertex order.

    Returns
    -------
    Supernodes
        With rows below each supernode: the unknowns of the later vertices linked to any
        vertex of its subtree (in postorder, the vertices from the subtree's first leaf to
        the supernode itself).  Eliminating the subtree fills in at most these rows, and the
        set is closed under the parent, as :class:`Supernodes` requires.
    """
    order = np.asarray(order, dtype=np.int64)
    A = _symmetric(adj)[order][:, order].tocsr()
    K = len(parent)
    sub_first = node_start[:-1].copy()  # first vertex of each supernode's subtree
    for k in range(K):
        if parent[k] >= 0:
            sub_first[parent[k]] = min(sub_first[parent[k]], sub_first[k])
    comps = np.arange(width)
    below = []
    for k in range(K):
        cols = A.indices[A.indptr[sub_first[k]] : A.indptr[node_start[k + 1]]]
        later = np.unique(cols[cols >= node_start[k + 1]])
        below.append((width * later[:, None] + comps[None, :]).reshape(-1))
    return Supernodes(width * np.asarray(node_start, dtype=np.int64), parent, below)


def _symmetric(adj):
    """The adjacency with its pattern made symmetric (values are not used), CSR."""
    a = adj.tocsr()
    return (a + a.T).tocsr() if (a != a.T).nnz else a


def _chain_order(adj, vs: np.ndarray) -> np.ndarray:
    """``vs`` ordered along their own induced graph: by connected piece, then by breadth-first
    level from a pseudo-peripheral vertex, then by index.

    A separator is a ring of stars; ordered along the ring, the stars of it that one subtree
    below touches are a few runs of consecutive rows, which the factorisation's extend-add
    then moves as whole blocks.
    """
    if len(vs) <= 2:
        return vs
    sub = adj[vs][:, vs]
    n_c, lab = connected_components(sub, directed=False)
    lev = np.zeros(len(vs), dtype=np.int64)
    for c in range(n_c):
        idx = np.flatnonzero(lab == c)
        if len(idx) > 1:
            lev[idx] = _peripheral_levels(sub[idx][:, idx])
    return vs[np.lexsort((vs, lev, lab))]


def _peripheral_levels(sub) -> np.ndarray:
    """Breadth-first levels of a connected graph from a pseudo-peripheral vertex."""
    d0 = shortest_path(sub, unweighted=True, indices=0, directed=False)
    d1 = shortest_path(sub, unweighted=True, indices=int(np.argmax(d0)), directed=False)
    return d1.astype(np.int64)


def _separator(adj, vs, leaf_size, balance):
    """Mask over ``vs`` of the separating breadth-first level, or None for a leaf."""
    n = len(vs)
    if n <= leaf_size:
        return None
    lev = _peripheral_levels(adj[vs][:, vs])
    cnt = np.bincount(lev)
    cum = np.cumsum(cnt)
    lo = balance * n
    cand = [lv for lv in range(1, len(cnt) - 1) if cum[lv - 1] >= lo and n - cum[lv] >= lo]
    if not cand:
        return None
    best = min(cand, key=lambda lv: (cnt[lv], lv))
    return lev == best


@dataclass
class Supernodes:
    """Symbolic structure of a supernodal Cholesky factor.

    Attributes
    ----------
    first : ndarray[K + 1]
        First variable (row) of each supernode; supernode k owns ``first[k]:first[k + 1]``,
        and ``first[K]`` is the matrix size.
    parent : ndarray[K]
        Parent supernode (> k), −1 for a root.
    below : list of ndarray[r_k]
        Sorted rows (≥ ``first[k + 1]``) of the factor's column block of supernode k below
        its diagonal block.  Must be closed: ``below[k]`` ⊆ the parent's own rows ∪
        ``below[parent]`` (true of the rows adjacent to a supernode's subtree in a
        nested-dissection order).

    Raises
    ------
    ValueError
        If the structure is not a valid elimination tree.
    """

    first: np.ndarray
    parent: np.ndarray
    below: list
    index: list = field(init=False, repr=False)  # own rows then ``below``, per supernode
    rel: list = field(init=False, repr=False)  # positions of ``below[k]`` in index[parent]
    runs: list = field(init=False, repr=False)  # rel as runs: (start in below, in parent, length)
    gather: list = field(init=False, repr=False)  # (j0, j1, a, rows, cols) per ancestor block

    def __post_init__(self):
        self.first = _integers(self.first, "first")
        self.parent = _integers(self.parent, "parent")
        self.below = [_integers(b, f"below[{k}]") for k, b in enumerate(self.below)]  # copies
        K = len(self.parent)
        if len(self.first) != K + 1 or len(self.below) != K or np.any(np.diff(self.first) <= 0):
            raise ValueError("first must be K + 1 increasing offsets, with K parents and belows")
        if self.first[0] != 0:
            raise ValueError(f"first[0] = {self.first[0]}: the first supernode starts at row 0")
        if np.any((self.parent >= K) | (self.parent < -1)):
            raise ValueError(f"parent: every entry must be in [-1, {K - 1}]")
        self.index, self.rel, self.runs, self.gather = [], [], [], []
        for k in range(K):
            b = self.below[k]
            if len(b) and b[-1] >= self.first[-1]:
                raise ValueError(f"supernode {k}: a row below is past the matrix's {self.n} rows")
            p = int(self.parent[k])
            if len(b) and (p <= k or np.any(np.diff(b) <= 0) or b[0] < self.first[k + 1]):
                raise ValueError(
                    f"supernode {k}: its rows below must be sorted and later, with a parent"
                )
            if p != -1 and p <= k:
                raise ValueError(f"supernode {k}: parent {p} must come after it")
            self.index.append(np.concatenate([np.arange(self.first[k], self.first[k + 1]), b]))
        for k in range(K):
            b, p = self.below[k], int(self.parent[k])
            if not len(b):
                self.rel.append(np.zeros(0, dtype=np.int64))
                self.runs.append([])
                self.gather.append([])
                continue
            rel = self._positions(p, b, k)
            self.rel.append(rel)
            cut = np.flatnonzero(np.diff(rel) != 1) + 1
            c0 = np.concatenate([[0], cut])
            c1 = np.append(cut, len(rel))
            self.runs.append(
                [(int(a), int(rel[a]), int(e - a)) for a, e in zip(c0, c1, strict=True)]
            )
            self.gather.append(self._gather_plan(k, b))

    def _gather_plan(self, k: int, b: np.ndarray) -> list:
        """Where the inverse's entries among supernode k's rows below come from: the column
        block of each ancestor a that owns some of them (a contiguous run j0:j1 of ``b``), its
        rows from that run on (all in a's index, by closure) and its columns (a slice where
        they are consecutive)."""
        owner = np.searchsorted(self.first, b, side="right") - 1
        starts = np.flatnonzero(np.diff(owner, prepend=-1))
        ends = np.append(starts[1:], len(b))
        plan = []
        for j0, j1 in zip(starts, ends, strict=True):
            a = int(owner[j0])
            cols = b[j0:j1] - self.first[a]
            if cols[-1] - cols[0] + 1 == len(cols):
                cols = slice(int(cols[0]), int(cols[-1]) + 1)
            plan.append((int(j0), int(j1), a, self._positions(a, b[j0:], k), cols))
        return plan

    def _positions(self, a: int, rows: np.ndarray, k: int) -> np.ndarray:
        """Positions of ``rows`` in supernode ``a``'s index (they must all be there)."""
        idx = self.index[a]
        pos = np.searchsorted(idx, rows)
        if np.any(pos >= len(idx)) or np.any(idx[np.minimum(pos, len(idx) - 1)] != rows):
            raise ValueError(f"supernode {k}: rows below are not in supernode {a}'s structure")
        return pos

    @property
    def n(self) -> int:
        """Matrix size."""
        return int(self.first[-1])

    def sizes(self) -> np.ndarray:
        """Own rows per supernode."""
        return np.diff(self.first)

    def flops(self) -> tuple[float, float]:
        """Leading-order flops of one factorisation and of the selected inverse."""
        s = self.sizes().astype(np.float64)
        r = np.array([len(b) for b in self.below], dtype=np.float64)
        fac = s**3 / 3 + s * s * r + s * r * r
        inv = 2 * s**3 / 3 + s * s * r + 2 * r * r * s + r * s * s
        return float(fac.sum()), float(inv.sum())


def _integers(a, name: str) -> np.ndarray:
    """``a`` as a new int64 array; integer-valued input only."""
    arr = np.array(a, copy=True)
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name}: must be integers (got {arr.dtype})")
    return arr.astype(np.int64).reshape(-1)


@dataclass
class SupernodalCholesky:
    """Cholesky factor ``N = L Lᵀ`` on a supernodal structure.

    Attributes
    ----------
    sn : Supernodes
        The structure.
    L11 : list of ndarray[s_k, s_k]
        Lower-triangular diagonal blocks (Fortran order).
    L21 : list of ndarray[r_k, s_k]
        The factor's rows ``sn.below[k]`` in the supernode's columns (Fortran order).
    """

    sn: Supernodes
    L11: list
    L21: list

    @classmethod
    def factor(cls, sn: Supernodes, blocks: list, overwrite: bool = False) -> SupernodalCholesky:
        """Factorise (multifrontal) from the supernodes' column blocks of the matrix.

        Parameters
        ----------
        sn : Supernodes
        blocks : list of ndarray[s_k + r_k, s_k]
            ``N[sn.index[k], own columns of k]``; of the diagonal block only the lower
            triangle is read.
        overwrite : bool
            Release each input block from the list once it is used (saves memory).

        Raises
        ------
        NotPositiveDefiniteError
            With the global row index where the factorisation broke down.
        """
        K = len(sn.parent)
        L11: list = [None] * K
        L21: list = [None] * K
        update: list = [None] * K  # Schur complement each supernode passes to its parent
        children: list = [[] for _ in range(K)]
        for k in range(K):
            if sn.parent[k] >= 0:
                children[sn.parent[k]].append(k)
        for k in range(K):
            s = int(sn.first[k + 1] - sn.first[k])
            r = len(sn.below[k])
            # The front: this supernode's columns of N, plus the children's Schur complements
            # added on the rows and columns they share (extend-add).  Only lower triangles
            # are read; the upper ones stay zero below the diagonal block (the Schur
            # complements are formed on their lower triangles only).
            F = np.zeros((s + r, s + r), order="F")
            F[:, :s] = blocks[k]
            if overwrite:
                blocks[k] = None
            for c in children[k]:
                # By runs of consecutive rows on both sides (a separator's stars are ordered
                # along it, so a child touches a few runs of them): whole-block adds, where a
                # fancy-indexed add of the r² entries ran at ~20 ns per entry.  Lower
                # triangle only, plus the diagonal runs' blocks.
                Uc = update[c]
                runs = sn.runs[c]
                for a, (ia, pa, la) in enumerate(runs):
                    for ib, pb, lb in runs[: a + 1]:
                        F[pa : pa + la, pb : pb + lb] += Uc[ia : ia + la, ib : ib + lb]
                update[c] = None
            U, info = dpotrf(F[:s, :s], lower=1, clean=1, overwrite_a=1)
            if info != 0:
                local = max(int(info) - 1, 0)
                row = int(sn.first[k]) + local
                raise NotPositiveDefiniteError(f"matrix not positive definite at row {row}", row)
            L11[k] = U
            if r:
                # L21 = F21 L11⁻ᵀ (dtrsm from the right); the parent's update F22 − L21 L21ᵀ
                # on its lower triangle (dsyrk, half the flops of a full product).
                X = dtrsm(1.0, U, F[s:, :s], side=1, lower=1, trans_a=1)
                L21[k] = X
                update[k] = dsyrk(-1.0, X, beta=1.0, c=F[s:, s:], lower=1, trans=0,
                                  overwrite_c=1)  # fmt: skip
            else:
                L21[k] = np.zeros((0, s), order="F")
        return cls(sn, L11, L21)

    @property
    def n(self) -> int:
        """Matrix size."""
        return self.sn.n

    def solve(self, b: np.ndarray) -> np.ndarray:
        """Solve ``N x = b``.

        Parameters
        ----------
        b : ndarray[n] or ndarray[n, m]

        Returns
        -------
        x : ndarray, same shape as ``b``
        """
        b = np.asarray(b, dtype=np.float64)
        vec = b.ndim == 1
        X = np.array(b[:, None] if vec else b, dtype=np.float64, order="C", copy=True)
        sn = self.sn
        K = len(sn.parent)
        for k in range(K):  # L y = b, supernodes in order
            o = slice(sn.first[k], sn.first[k + 1])
            y = dtrsm(1.0, self.L11[k], X[o], side=0, lower=1)
            X[o] = y
            if len(sn.below[k]):
                X[sn.below[k]] -= self.L21[k] @ y
        for k in range(K - 1, -1, -1):  # Lᵀ x = y, in reverse
            o = slice(sn.first[k], sn.first[k + 1])
            r = X[o]
            if len(sn.below[k]):
                r = r - self.L21[k].T @ X[sn.below[k]]
            X[o] = dtrsm(1.0, self.L11[k], r, side=0, lower=1, trans_a=1)
        return X[:, 0] if vec else X

    def selected_inverse(self) -> list:
        """``N⁻¹`` on the factor's pattern: each supernode's column block.

        Returns
        -------
        Z : list of ndarray[s_k + r_k, s_k]
            ``(N⁻¹)[sn.index[k], own columns of k]``, the diagonal block exactly symmetric.

        Notes
        -----
        Takahashi's recurrence from the root down: with W = L21 L11⁻¹ and Z_RR the inverse's
        entries among the rows below (in the ancestors' blocks, already computed: the rows
        below a supernode are coupled to each other in the factor, so every pair of them is
        on the pattern), Z21 = −Z_RR W and Z11 = (L11 L11ᵀ)⁻¹ + Wᵀ Z_RR W.
        """
        sn = self.sn
        K = len(sn.parent)
        Z: list = [None] * K
        for k in range(K - 1, -1, -1):
            Linv, info = dtrtri(self.L11[k], lower=1)
            if info != 0:
                raise NotPositiveDefiniteError(f"singular supernode {k}", int(sn.first[k]))
            # L11⁻ᵀ L11⁻¹ (dlauum, lower triangle; dtrtri kept the upper zeros of the factor).
            Zkk = np.ascontiguousarray(dlauum(Linv, lower=1, overwrite_c=0)[0])
            s = Zkk.shape[0]
            r = len(sn.below[k])
            if r:
                W = dtrmm(1.0, Linv, self.L21[k], side=1, lower=1)  # L21 L11⁻¹
                ZRR = np.empty((r, r))
                for j0, j1, a, rows, cols in sn.gather[k]:
                    # Rows gathered whole (contiguous in the C-order block), then the columns:
                    # ~3× faster than one two-axis fancy index.
                    if isinstance(cols, slice):
                        ZRR[j0:, j0:j1] = Z[a][rows, cols]
                    else:
                        ZRR[j0:, j0:j1] = Z[a].take(rows, axis=0).take(cols, axis=1)
                    ZRR[j0:j1, j1:] = ZRR[j1:, j0:j1].T
                ZW = ZRR @ W
                _add_lower_product(Zkk, W, ZW)  # Zkk += Wᵀ Z_RR W, lower triangle only
                block = np.empty((s + r, s))
                np.negative(ZW, out=block[s:])
            else:
                block = np.empty((s, s))
            _mirror_lower(Zkk)
            block[:s] = Zkk
            Z[k] = block
        return Z

    def log_det(self) -> float:
        """log det N."""
        return float(2.0 * sum(np.sum(np.log(np.diag(d))) for d in self.L11))


def _add_lower_product(C: np.ndarray, A: np.ndarray, B: np.ndarray, panel: int = 256) -> None:
    """``C += Aᵀ B`` on the lower triangle of ``C`` only, for a symmetric result.

    Parameters
    ----------
    C : ndarray[n, n]
        Updated in place; its strict upper triangle is left as it was (or partly updated).
    A, B : ndarray[m, n]
        With ``Aᵀ B`` symmetric (``A = W``, ``B = Z W``).
    panel : int
        Columns per panel: each panel's product starts at its diagonal, which saves nearly
        half of the 2 m n² flops of the full product while keeping matrix-matrix BLAS calls.
    """
    n = C.shape[0]
    for c0 in range(0, n, panel):
        c1 = min(c0 + panel, n)
        C[c0:, c0:c1] += A[:, c0:].T @ B[:, c0:c1]


def _mirror_lower(C: np.ndarray, panel: int = 128) -> None:
    """Copy the strict lower triangle of the square ``C`` onto its upper triangle, in place.

    By panels of columns (a strided block copy each, and a small triangle at the diagonal):
    ~2.5× faster than one fancy-indexed assignment of the n²/2 upper entries.
    """
    n = C.shape[0]
    for c0 in range(0, n, panel):
        c1 = min(c0 + panel, n)
        C[c0:c1, c1:] = C[c1:, c0:c1].T
        D = C[c0:c1, c0:c1]
        iu = np.triu_indices(c1 - c0, 1)
        D[iu] = D.T[iu]
