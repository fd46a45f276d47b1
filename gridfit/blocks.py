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
from scipy.linalg import cholesky, solve_triangular
from scipy.linalg.blas import dtrmm
from scipy.linalg.lapack import dlauum, dtrtri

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
    """

    sizes: np.ndarray
    offsets: np.ndarray
    diag: list
    sub: list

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
            Reuse the input arrays for the factor (saves memory).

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
        for k in range(K):
            S = diag[k] if overwrite else diag[k].copy()
            if k > 0:
                # S −= L_{k,k−1} L_{k,k−1}ᵀ (only the lower triangle matters for potrf).
                S -= Ls[k - 1] @ Ls[k - 1].T
            try:
                Lkk = cholesky(S, lower=True, overwrite_a=True, check_finite=False)
            except np.linalg.LinAlgError as exc:
                # LAPACK reports the order of the leading minor that failed.
                msg = str(exc)
                digits = "".join(ch if ch.isdigit() else " " for ch in msg).split()
                local = int(digits[0]) - 1 if digits else 0
                raise NotPositiveDefiniteError(
                    f"matrix not positive definite at row {offsets[k] + local}",
                    int(offsets[k] + local),
                ) from None
            Ld.append(Lkk)
            if k < K - 1:
                # L_{k+1,k} = N_{k+1,k} L_kkᵀ⁻¹, i.e. solve L_kk X = N_{k+1,k}ᵀ.
                X = solve_triangular(Lkk, sub[k].T, lower=True, check_finite=False)
                Ls.append(np.ascontiguousarray(X.T))
        return cls(sizes, offsets, Ld, Ls)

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
        y = np.empty_like(B)
        for k in range(K):
            r = B[off[k] : off[k + 1]]
            if k > 0:
                r = r - self.sub[k - 1] @ y[off[k - 1] : off[k]]
            y[off[k] : off[k + 1]] = solve_triangular(
                self.diag[k], r, lower=True, check_finite=False
            )
        x = np.empty_like(B)
        for k in range(K - 1, -1, -1):
            r = y[off[k] : off[k + 1]]
            if k < K - 1:
                r = r - self.sub[k].T @ x[off[k + 1] : off[k + 2]]
            x[off[k] : off[k + 1]] = solve_triangular(
                self.diag[k], r, lower=True, trans="T", check_finite=False
            )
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
            # LAPACK on the triangles: L⁻¹ by dtrtri, L⁻ᵀL⁻¹ by dlauum (b³/3 each) and
            # W = L_{k+1,k} L⁻¹ by dtrmm (b³), where dense products would cost 2b³ each.
            Linv, info = dtrtri(self.diag[k], lower=1)
            if info != 0:
                raise NotPositiveDefiniteError(f"singular diagonal block {k}", int(self.offsets[k]))
            Linv = np.tril(Linv)
            Zkk, info = dlauum(Linv, lower=1)  # lower triangle of L⁻ᵀ L⁻¹
            Zkk = np.tril(Zkk)
            Zkk += np.tril(Zkk, -1).T
            if k < K - 1:
                W = dtrmm(1.0, Linv, self.sub[k], side=1, lower=1)
                ZW = Zd[k + 1] @ W
                Zs[k] = -ZW
                Zkk += W.T @ ZW
            Zd[k] = 0.5 * (Zkk + Zkk.T)
        return Zd, Zs

    def log_det(self) -> float:
        """log det N."""
        return float(2.0 * sum(np.sum(np.log(np.diag(d))) for d in self.diag))
