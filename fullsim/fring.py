"""Step 4, FRING (model §9): fringe estimation from the counts of one readout.

In: the (noisy, possibly co-added) counts of every spectral bin and PZT cell,
``Tensor[B, n_bins, n_cells]``, and the readout-noise variance of the readout.  Out: per bin the
fringe phase and visibility, the residual delay δd by the phase-delay method, its formal error,
and a lock-loss flag from the fringe data alone (model §6), as a :class:`FringeEstimate`.

Estimator (model §9).  Per bin i, the unweighted linear least-squares fit of
F_j = a + b cos(k x̄_j) + c sin(k x̄_j) over the cells, k = 2π/λ_i, the linear form of
F₀ [1 + V s cos(k x̄ + φ)] (s = sinc(π Δx / λ), the cell-integration contrast):
a = F₀, b = F₀ V s cos φ, c = −F₀ V s sin φ, hence φ = atan2(−c, b) and V s = √(b² + c²)/a.
The design matrix is fixed, so its 3 × n_cells pseudo-inverse per bin is computed once; the
pseudo-inverses of all bins and the covariance maps of the bias corrections form one
block-diagonal matrix applied with a single matmul.  Phase delay δd = Σ_i k_i φ_i / Σ_i k_i².

Choices where the model leaves room (also in docs/model.md):

- The reported visibility is divided by the cell sinc, so that it estimates the true V (the
  quantity configured per bin and compared in model §15.2) rather than the contrast V s.
- Low-light bias corrections (model §9; derivation in docs/fringe_bias.md) are the second-order
  delta-method terms ½ tr(H Σ) of φ and of V s, with Σ the covariance of (a, b, c) from the
  linear fit under cell variance μ_j + n_reads σ_r², both evaluated at the estimated
  parameters (μ̂_j the fitted counts).  They are valid while the fringe signal-to-noise ratio
  ρ = 1/σ_φ is large (≥ 5 or so); at the model's photon levels (>= 30 counts per cell per
  readout, one read) σ_φ ≈ 0.10-0.11 rad, ρ ≈ 9-10.
- Lock loss is a χ² test of the consistency of the per-bin phases with one common delay:
  χ² = Σ_i w_i (φ_i − k_i d_w)², w_i = 1/σ²_φi (σ_φi propagated from Σ), d_w the weighted
  delay.  In lock χ² follows χ²
  with n_bins − 1 degrees of freedom; a wrapped bin is inconsistent by about two thirds of a
  fringe (without noise, χ² >= 400 at 30 counts per cell for any wrapped |δ| <= 4 µm).  The
  tail of the in-lock χ² is a few times heavier than χ²₃ at 30 counts per cell (measured over
  1.2e7 readouts: P(χ² > 30) = 2.3e-6, P(χ² > 40) ~ 1e-7 against 1.4e-6 and 1.1e-8 for χ²₃),
  so the default threshold is 60 (χ²₃ tail 6e-13; none of the 1.2e7 exceeded 45), which keeps
  false alarms far below one per observation and still flags a wrap at visibility 0.5
  (noiseless wrapped χ² >= 104 there).
  Non-finite estimates (no light) are flagged too.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from fullsim.compiled import fused, fused_enabled
from fullsim.white import cell_sinc

__all__ = [
    "LOCK_CHI2_THRESHOLD",
    "PHASE_SIGMA_FLOOR_RAD",
    "FitMatrices",
    "FringeEstimate",
    "fit_matrices",
    "estimate_fringes",
    "reference_fit_scipy",
]

LOCK_CHI2_THRESHOLD = 60.0
PHASE_SIGMA_FLOOR_RAD = 1e-3

# Order of the six covariance components of (a, b, c) in FitMatrices.cov_*.
_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


class FitMatrices(NamedTuple):
    """Fixed matrices of the per-bin linear fit (build once with :func:`fit_matrices`).

    Attributes
    ----------
    weights : Tensor[n_bins * n_cells, n_bins * 9]
        Block-diagonal map from the flattened counts of a readout to, per bin, (a, b, c) and the
        photon part of their covariance at the fitted counts μ̂ = D p,
        Σ_mn = Σ_j P_mj P_nj μ̂_j (six components in ``_PAIRS`` order: aa, ab, ac, bb, bc, cc).
        Both are linear in the counts, so one matmul gives them all.
    cov_readout : Tensor[6 * n_bins]
        Covariance of (a, b, c) per unit readout variance per cell, Σ_j P_mj P_nj, in the
        same component-major order as the covariance columns of ``weights``.
    k_per_m : Tensor[n_bins]
        Wavenumbers 2π/λ_i, rad per metre.
    k2 : Tensor[n_bins]
        k_i², rad² per m².
    delay_weights : Tensor[n_bins]
        k_i / Σ k², metres per radian: δd = φ @ delay_weights.
    sum_k2 : Tensor[]
        Σ_i k_i², rad² per m².
    sinc : Tensor[n_bins]
        Cell-integration contrast sinc(π Δx / λ_i).
    """

    weights: Tensor
    cov_readout: Tensor
    k_per_m: Tensor
    k2: Tensor
    delay_weights: Tensor
    sum_k2: Tensor
    sinc: Tensor


class FringeEstimate(NamedTuple):
    """Result of :func:`estimate_fringes` for a batch of readouts.

    Attributes
    ----------
    phase_rad : Tensor[B, n_bins]
        Fringe phase φ_i = k_i δ (bias-corrected when asked), radians.
    visibility : Tensor[B, n_bins]
        Visibility V_i, divided by the cell sinc (bias-corrected when asked).
    delay_m : Tensor[B]
        Residual delay δd = Σ k φ / Σ k², metres.
    delay_sigma_m : Tensor[B]
        Formal error of δd from the propagated phase variances, metres.
    phase_sigma_rad : Tensor[B, n_bins]
        Formal error of each φ_i, radians.
    chi2 : Tensor[B]
        Phase-consistency statistic of the lock-loss test (n_bins − 1 degrees of freedom).
    lock_lost : Tensor[B], bool
        χ² above the threshold, or a non-finite estimate.
    a, b, c : Tensor[B, n_bins]
        Fitted linear coefficients, counts.
    """

    phase_rad: Tensor
    visibility: Tensor
    delay_m: Tensor
    delay_sigma_m: Tensor
    phase_sigma_rad: Tensor
    chi2: Tensor
    lock_lost: Tensor
    a: Tensor
    b: Tensor
    c: Tensor


def fit_matrices(
    wavelengths_m: np.ndarray,
    cell_centres_m: np.ndarray,
    cell_width_m: float,
    device: torch.device | str | None = None,
) -> FitMatrices:
    """Precompute the per-bin pseudo-inverses and covariance maps of the linear fringe fit.

    Parameters
    ----------
    wavelengths_m : np.ndarray[n_bins]
        Bin wavelengths λ_i, metres.
    cell_centres_m : np.ndarray[n_cells]
        PZT cell centres x̄_j, metres.
    cell_width_m : float
        Cell width Δx, metres.
    device : torch device, optional
        Where the tensors live (CPU by default).

    Returns
    -------
    FitMatrices
    """
    lam = np.asarray(wavelengths_m, dtype=np.float64)
    xbar = np.asarray(cell_centres_m, dtype=np.float64)
    k = 2.0 * np.pi / lam
    kx = k[:, None] * xbar[None, :]
    # D[i, j, :] = (1, cos k_i x̄_j, sin k_i x̄_j)
    D = np.stack([np.ones_like(kx), np.cos(kx), np.sin(kx)], axis=-1)
    P = np.linalg.solve(np.einsum("ijm,ijn->imn", D, D), np.swapaxes(D, 1, 2))  # [nb, 3, nc]
    Q = np.stack([P[:, m, :] * P[:, n, :] for m, n in _PAIRS], axis=1)  # [nb, 6, nc]
    QD = np.einsum("iqj,ijm->iqm", Q, D)  # [nb, 6, 3]: photon covariance from p
    per_bin = np.concatenate([P, QD @ P], axis=1)  # [nb, 9, nc]: counts -> (p, Σ_photon)
    nb, nc = kx.shape
    # Output columns component-major (column q * nb + i for component q of bin i), so that
    # each component of all bins is one contiguous slice of the matmul result.
    W = np.zeros((nb * nc, 9 * nb))
    for i in range(nb):
        W[i * nc : (i + 1) * nc, i::nb] = per_bin[i].T

    def as_t(x: np.ndarray) -> Tensor:
        return torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float64, device=device)

    return FitMatrices(
        weights=as_t(W),
        cov_readout=as_t(Q.sum(axis=-1).T.reshape(-1)),
        k_per_m=as_t(k),
        k2=as_t(k * k),
        delay_weights=as_t(k / np.sum(k * k)),
        sum_k2=as_t(np.sum(k * k)),
        sinc=as_t(cell_sinc(lam, cell_width_m)),
    )


def estimate_fringes(
    counts: Tensor,
    mats: FitMatrices,
    readout_sigma_counts: float,
    n_reads: float | Tensor = 1.0,
    photon_noise: bool = True,
    bias_correction: bool = True,
    lock_chi2_threshold: float = LOCK_CHI2_THRESHOLD,
    phase_sigma_floor_rad: float = PHASE_SIGMA_FLOOR_RAD,
) -> FringeEstimate:
    """Fit the fringes of a batch of readouts and form the phase delay (model §9).

    Parameters
    ----------
    counts : Tensor[B, n_bins, n_cells], float64
        Counts of every bin and cell of one readout (co-added over the readout's ramps).
    mats : FitMatrices
        From :func:`fit_matrices` for the same bins and cells.
    readout_sigma_counts : float
        Readout noise per cell per detector read, counts (3).
    n_reads : float or Tensor[B]
        Detector reads summed into each cell (see ``fullsim.white.noisy_counts``); readout
        variance per cell n_reads σ_r².
    photon_noise : bool
        Whether the counts carry photon noise (the Poisson term of the cell variance).  With no
        photon noise and σ_r = 0 the covariance is zero and the corrections vanish.
    bias_correction : bool
        Apply the second-order low-light bias corrections of φ and V (on by default).
    lock_chi2_threshold : float
        Threshold of the phase-consistency χ² above which a readout is flagged lock-lost.
    phase_sigma_floor_rad : float
        Added in quadrature to each σ_φ in the χ² weights only, so that noiseless runs (zero
        covariance) keep a finite, meaningful test; 1e-3 rad changes σ_φ ≈ 0.1 rad by 0.005 %.

    Returns
    -------
    FringeEstimate

    Notes
    -----
    With Σ the covariance of (a, b, c), A² = b² + c² and
    S_⊥ = c² Σ_bb − 2 b c Σ_bc + b² Σ_cc (A² times the variance across the phasor), the
    corrections subtracted from φ̂ and from V̂ s = A/a are (docs/fringe_bias.md)::

        β_φ = [(b² − c²) Σ_bc − b c (Σ_bb − Σ_cc)] / A⁴
        β_V = A Σ_aa / a³ − (b Σ_ab + c Σ_ac) / (a² A) + S_⊥ / (2 a A³)

    and var φ = S_⊥ / A⁴.
    """
    B, nb = counts.shape[0], mats.k_per_m.shape[0]
    out = counts.reshape(B, -1) @ mats.weights  # [B, 9 nb], component-major
    a, b, c = out[:, :nb], out[:, nb : 2 * nb], out[:, 2 * nb : 3 * nb]
    R = readout_sigma_counts**2 * torch.as_tensor(n_reads, dtype=torch.float64, device=out.device)
    if R.ndim == 1:
        R = R[:, None]
    # The elementwise rest in one loop where kernels are compiled (fullsim.compiled; the
    # arctangent, the square root and the sums stay eager, so the bits are the same either way).
    bb, cc = b * b, c * c
    A2 = bb + cc
    per_bin = _per_bin_fused if fused_enabled(counts) else _per_bin
    phase, contrast, var_phase, w, wp = per_bin(
        out, R, mats.cov_readout, torch.atan2(-c, b), bb, cc, A2, torch.sqrt(A2), nb,
        photon_noise, bias_correction, phase_sigma_floor_rad**2,
    )  # fmt: skip
    delay = phase @ mats.delay_weights
    delay_sigma = torch.sqrt(var_phase @ mats.k2) / mats.sum_k2
    s1 = wp @ mats.k_per_m
    chi2 = (wp * phase).sum(-1) - s1 * s1 / (w @ mats.k2)
    return FringeEstimate(
        phase_rad=phase,
        visibility=contrast / mats.sinc,
        delay_m=delay,
        delay_sigma_m=delay_sigma,
        phase_sigma_rad=torch.sqrt(var_phase),
        chi2=chi2,
        lock_lost=~(chi2 <= lock_chi2_threshold),
        a=a,
        b=b,
        c=c,
    )


def _per_bin(out, R, cov_readout, phase, bb, cc, A2, A, nb: int, photon_noise: bool,
             bias_correction: bool, phase_floor2_rad2: float):  # fmt: skip
    """The elementwise part of :func:`estimate_fringes` per readout and bin, ``[B, nb]`` each:
    the corrected phase, the contrast V̂ s, var φ, the χ² weight w and w φ, from the fit's
    components ``out [B, 9 nb]``, the readout variance R, the arctangent ``phase``
    (uncorrected), b², c², A² = b² + c² and the amplitude ``A`` = √A² (computed once by the
    caller) and σ_floor² (``phase_floor2_rad2``, rad²).  No square root inside: eager
    torch's is not always correctly rounded and the compiled loop's is
    (:mod:`fullsim.compiled`)."""
    a, b, c = out[:, :nb], out[:, nb : 2 * nb], out[:, 2 * nb : 3 * nb]
    cov = R * cov_readout
    if photon_noise:
        cov = out[:, 3 * nb :] + cov
    s_aa, s_ab, s_ac, s_bb, s_bc, s_cc = cov.view(-1, 6, nb).unbind(1)
    bc = b * c
    s_perp = cc * s_bb - 2.0 * bc * s_bc + bb * s_cc
    inv_A4 = 1.0 / (A2 * A2)
    contrast = A / a
    if bias_correction:
        phase = phase - ((bb - cc) * s_bc - bc * (s_bb - s_cc)) * inv_A4
        inv_a = 1.0 / a
        contrast = contrast - inv_a * (
            contrast * inv_a * s_aa - (b * s_ab + c * s_ac) * inv_a / A + 0.5 * s_perp / (A * A2)
        )
    var_phase = s_perp * inv_A4
    w = 1.0 / (var_phase + phase_floor2_rad2)
    return phase, contrast, var_phase, w, w * phase


_per_bin_fused = fused(_per_bin)


def reference_fit_scipy(
    counts: np.ndarray,
    wavelengths_m: np.ndarray,
    cell_centres_m: np.ndarray,
    cell_width_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Test oracle: direct nonlinear fit of F₀_i [1 + V_i s_i cos(k_i x̄_j + φ_i)] by scipy.

    Not for the hot loop (a Python loop over rows and bins).  Minimises the same unweighted
    sum of squares as the linear fit, from a start that does not use it (the mean, the
    peak-to-peak range and a 64-point phase scan).

    Parameters
    ----------
    counts : np.ndarray[B, n_bins, n_cells]
        Counts per bin and cell.
    wavelengths_m, cell_centres_m, cell_width_m
        As for :func:`fit_matrices`.

    Returns
    -------
    F0 : np.ndarray[B, n_bins]
        Mean counts per cell.
    visibility : np.ndarray[B, n_bins]
        V_i (the true-V scale: the cell sinc is in the model).
    phase_rad : np.ndarray[B, n_bins]
        φ_i in (−π, π].
    """
    from scipy.optimize import least_squares

    counts = np.asarray(counts, dtype=np.float64)
    lam = np.asarray(wavelengths_m, dtype=np.float64)
    xbar = np.asarray(cell_centres_m, dtype=np.float64)
    s = cell_sinc(lam, cell_width_m)
    B, nb, _ = counts.shape
    F0 = np.empty((B, nb))
    V = np.empty((B, nb))
    phi = np.empty((B, nb))
    scan = np.linspace(-np.pi, np.pi, 64, endpoint=False)
    for r in range(B):
        for i in range(nb):
            y = counts[r, i]
            kx = 2.0 * math.pi / lam[i] * xbar

            def resid(q, y=y, kx=kx, si=s[i]):
                return q[0] * (1.0 + q[1] * si * np.cos(kx + q[2])) - y

            m0 = y.mean()
            v0 = max(np.ptp(y) / (2.0 * abs(m0) * s[i]), 1e-3) if m0 != 0 else 0.5
            p0 = scan[np.argmin([np.sum(resid((m0, v0, ph)) ** 2) for ph in scan])]
            sol = least_squares(
                resid, x0=(m0, v0, p0), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15
            )
            f0, v, ph = sol.x
            if v < 0:
                v, ph = -v, ph + math.pi
            F0[r, i], V[r, i], phi[r, i] = f0, v, math.atan2(math.sin(ph), math.cos(ph))
    return F0, V, phi
