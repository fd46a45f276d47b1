"""Grid solution (model §13), linear algebra of the reduced star system: block Cholesky.

In: the diagonal and sub-diagonal blocks of a symmetric positive-definite block-tridiagonal
matrix.  Out: its Cholesky factor, solves with it, and its *selected inverse* (the diagonal and
sub-diagonal blocks of the inverse), all dense-block LAPACK/BLAS work.

Why block-tridiagonal: after the tile parameters are eliminated, two stars are coupled only if
some tile observed both, i.e. if they are less than one FoR diameter apart.  Ordering the stars
by breadth-first levels of that co-observation graph makes every coupling fall inside a level or
between consecutive levels, so the reduced normal matrix is exactly block-tridiagonal in the
levels (rings on the sky).  Factorising it costs Σ b_k³ instead of n³ (about 1e11 rather than
1e12 flops at the nominal scale) and holds only Σ b_k² numbers instead of n².
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg.blas import dsyrk, dtrmm, dtrsm
from scipy.linalg.lapack import dlauum, dpotrf, dtrtri

__all__ = ["BlockTridiagonalCholesky", "NotPositiveDefiniteError"]


class NotPositiveDefiniteError(np.linalg.LinAlgError):
    """The matrix is not (numerically) positive definite; ``index`` is the failing row."""

    def __init__(self, message: str, index: int):
        super().__init__(message)
        self.index = index


@dataclass
class BlockTridiagonalCholesky:
    """Cholesky factor ``N = L Lᵀ`` of a block-tridiagonal SPD matrix.

    Attributes
    ----------
    sizes : ndarray[K]
        Block sizes b_k.
    offsets : ndarray[K + 1]
        First row of each block (and the total size last).
    diag : list of ndarray[b_k, b_k]
        Lower-triangular diagonal blocks L_kk.
    sub : list of ndarray[b_{k+1}, b_k]
        Sub-diagonal blocks L_{k+1,k}.
    starts : list of int, optional
        The first column of each ``sub[k]`` that is not zero (its columns before it are zero);
        the solves skip the rest.  Default: found from ``sub``.
    """

    sizes: np.ndarray
    offsets: np.ndarray
    diag: list
    sub: list
    starts: list | None = None

    def __post_init__(self):
        if self.starts is None:
            self.starts = [_first_nonzero_column(X) for X in self.sub]

    @classmethod
    def factor(cls, diag: list, sub: list, overwrite: bool = False) -> BlockTridiagonalCholesky:
        """Factorise from the blocks of the matrix.

        Parameters
        ----------
        diag : list of ndarray[b_k, b_k]
            Diagonal blocks (symmetric; only the lower triangle is read).
        sub : list of ndarray[b_{k+1}, b_k]
            Sub-diagonal blocks N_{k+1,k} (length K − 1).
        overwrite : bool
            Reuse the input arrays for the factor, or release them from the lists as soon as
            they are used (saves memory).

        Raises
        ------
        NotPositiveDefiniteError
            With the global row index where the factorisation broke down.
        """
        sizes = np.array([d.shape[0] for d in diag], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        K = len(diag)
        if len(sub) != max(K - 1, 0):
            raise ValueError(f"{K} diagonal blocks need {K - 1} sub-diagonal blocks")
        Ld: list = []
        Ls: list = []
        starts: list = []  # first nonzero column of each sub-diagonal block
        for k in range(K):
            # LAPACK/BLAS on the Fortran-order views (the transposes) of the C-order blocks, so
            # that no call copies its operands: the lower triangle of a C-order block is the
            # upper triangle of its transpose.
            S = (diag[k] if overwrite else diag[k].copy()).T
            if k > 0:
                # S −= L_{k,k−1} L_{k,k−1}ᵀ on the triangle potrf reads: dsyrk, half the flops
                # of the full product, over the columns of L_{k,k−1} that are not zero.
                Xt = Ls[k - 1][:, starts[k - 1] :].T
                S = dsyrk(-1.0, Xt, beta=1.0, c=S, trans=1, lower=0, overwrite_c=1)
            U, info = dpotrf(S, lower=0, clean=1, overwrite_a=1)  # S = Uᵀ U, U = L_kkᵀ
            if info != 0:
                # LAPACK reports the order of the leading minor that failed.
                local = max(int(info) - 1, 0)
                raise NotPositiveDefiniteError(
                    f"matrix not positive definite at row {offsets[k] + local}",
                    int(offsets[k] + local),
                )
            Ld.append(U.T)
            if k < K - 1:
                # L_{k+1,k} = N_{k+1,k} L_kkᵀ⁻¹, i.e. L_{k+1,k}ᵀ = U⁻ᵀ N_{k+1,k}ᵀ (dtrsm).  The
                # columns of N_{k+1,k} before its first nonzero one stay zero in L_{k+1,k}
                # (U⁻ᵀ is lower triangular), so only the trailing triangle of U takes part:
                # an ordering that puts a block's stars coupled to the next block last saves
                # that much of the solve and of the next block's update.
                c = _first_nonzero_column(sub[k])
                starts.append(c)
                X = np.zeros((sizes[k], sizes[k + 1]), order="F")
                if c < sizes[k]:
                    X[c:] = dtrsm(1.0, U[c:, c:], sub[k][:, c:].T, side=0, lower=0, trans_a=1)
                if overwrite:
                    sub[k] = None  # the caller gave the input up: release it now
                Ls.append(X.T)
        return cls(sizes, offsets, Ld, Ls, starts)

    @property
    def n(self) -> int:
        """Matrix size."""
        return int(self.offsets[-1])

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
        B = b[:, None] if vec else b
        off = self.offsets
        K = len(self.diag)
        # BLAS dtrsm on the Fortran-order view U = L_kkᵀ of each C-order diagonal block, and
        # the couplings through the columns of L_{k+1,k} from its first nonzero one only (the
        # rows of the solution it touches): ~20 % of the sub-diagonal blocks' reads saved.
        y = np.empty((self.n, B.shape[1]), order="F")
        for k in range(K):
            r = B[off[k] : off[k + 1]]
            if k > 0:
                c = self.starts[k - 1]
                r = r - self.sub[k - 1][:, c:] @ y[off[k - 1] + c : off[k]]
            y[off[k] : off[k + 1]] = dtrsm(1.0, self.diag[k].T, r, side=0, lower=0, trans_a=1)
        x = y  # solved in place, from the last block upwards
        for k in range(K - 1, -1, -1):
            r = y[off[k] : off[k + 1]]
            if k < K - 1:
                c = self.starts[k]
                r = r.copy()
                r[c:] -= self.sub[k][:, c:].T @ x[off[k + 1] : off[k + 2]]
            x[off[k] : off[k + 1]] = dtrsm(1.0, self.diag[k].T, r, side=0, lower=0, trans_a=0)
        x = np.ascontiguousarray(x)
        return x[:, 0] if vec else x

    def matvec_factor_t(self, x: np.ndarray) -> np.ndarray:
        """``Lᵀ x`` (used for quadratic forms xᵀ N x = |Lᵀ x|²)."""
        off = self.offsets
        K = len(self.diag)
        out = np.empty_like(x)
        for k in range(K):
            v = self.diag[k].T @ x[off[k] : off[k + 1]]
            if k < K - 1:
                v += self.sub[k].T @ x[off[k + 1] : off[k + 2]]
            out[off[k] : off[k + 1]] = v
        return out

    def selected_inverse(self) -> tuple[list, list]:
        """Diagonal and sub-diagonal blocks of ``N⁻¹``.

        Returns
        -------
        Zd : list of ndarray[b_k, b_k]
            (N⁻¹)_kk, symmetric.
        Zs : list of ndarray[b_{k+1}, b_k]
            (N⁻¹)_{k+1,k}.

        Notes
        -----
        From Lᵀ Z = L⁻¹ (block rows k and k+1 of an upper block-bidiagonal system), with
        W_k = L_{k+1,k} L_kk⁻¹:  Z_{k+1,k} = −Z_{k+1,k+1} W_k and
        Z_kk = (L_kk L_kkᵀ)⁻¹ + W_kᵀ Z_{k+1,k+1} W_k, from the last block upwards.  The cost
        is a few b³ per block, like the factorisation.
        """
        K = len(self.diag)
        Zd: list = [None] * K
        Zs: list = [None] * max(K - 1, 0)
        for k in range(K - 1, -1, -1):
            # LAPACK on the triangles, on Fortran-order views (U = L_kkᵀ is the transpose of
            # the C-order lower factor, no copy): U⁻¹ = L⁻ᵀ by dtrtri, U⁻¹U⁻ᵀ = L⁻ᵀL⁻¹ by dlauum
            # (b³/3 each) and Wᵀ = L⁻ᵀ L_{k+1,k}ᵀ by dtrmm (b³), where dense products would
            # cost 2b³ each.
            Uinv, info = dtrtri(self.diag[k].T, lower=0)
            if info != 0:
                raise NotPositiveDefiniteError(f"singular diagonal block {k}", int(self.offsets[k]))
            if k < K - 1:
                W = dtrmm(1.0, Uinv, self.sub[k].T, side=0, lower=0).T  # L_{k+1,k} L⁻¹
            # The strict lower triangle of Uinv (the factor's zeros, kept by dtrtri) stays zero
            # through dlauum, so the C-order view is the lower triangle of (L Lᵀ)⁻¹.
            Zkk = dlauum(Uinv, lower=0, overwrite_c=1)[0].T
            if k < K - 1:
                ZW = Zd[k + 1] @ W
                _add_lower_product(Zkk, W, ZW)  # Zkk += Wᵀ Z W, lower triangle only
                np.negative(ZW, out=ZW)
                Zs[k] = ZW
            _mirror_lower(Zkk)  # exactly symmetric
            Zd[k] = Zkk
        return Zd, Zs

    def log_det(self) -> float:
        """log det N."""
        return float(2.0 * sum(np.sum(np.log(np.diag(d))) for d in self.diag))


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


def _first_nonzero_column(B: np.ndarray) -> int:
    """Index of the first column of ``B`` with a nonzero entry (``B.shape[1]`` if none)."""
    nz = np.flatnonzero(np.any(B != 0.0, axis=0))
    return int(nz[0]) if len(nz) else B.shape[1]
