"""Step 2, WHITE (model §7), and the photon/readout part of step 3, WHPERT (model §8).

In: the residual delay δ = d_geometric − d_line of each observation at the midpoint of every
PZT sub-step (``Tensor[B, n_cells]``, metres), the star's counts per bin per cell per
millisecond F₀ and the per-bin visibility.  Out: the expected counts of every spectral bin and
PZT cell (``Tensor[B, n_bins, n_cells]``), and their noisy version (Poisson photons, then
Gaussian readout noise) drawn from caller-supplied standard normals.

Model (model §7)::

    F_ij = F₀ [1 + V_i sinc(π Δx / λ_i) cos(2π (x̄_j + δ_j) / λ_i)],   sinc(u) = sin(u) / u

with λ_i the centre of spectral bin i, x̄_j the centre of PZT cell j and Δx its width.  The
sinc is the mean of the fringe over the cell's PZT travel: the PZT moves uniformly through the
cell while δ_j is held at the sub-step midpoint value.

Choices where the model leaves room (also in docs/model.md):

- Co-adding.  A science readout co-adds N_co ramps.  The caller sums the expected counts of the
  N_co ramps (each with its own δ_j) and draws the noise once on the sum; the Poisson draw of a
  sum of independent Poisson counts is the Poisson draw of the summed mean, so this is exact.
- Readout noise of a co-added readout.  model §8 gives N(0, 3 counts) "per cell per readout" and
  a science readout cadence of N_co ms chosen so that a cell holds >= 30 counts, which only makes
  sense if the charge of the N_co ramps is accumulated on the chip (synchronously with the PZT)
  and read once: variance σ_r² per cell per readout, ``n_reads = 1``.  Digital co-adding of
  N_co separate 1 ms reads (variance N_co σ_r²) is available as ``n_reads = N_co``.
- Photon noise off: the expected counts are returned as they are (not rounded), so noiseless
  runs keep the exact fringe.
- Random numbers.  The kernel draws nothing itself: it takes pre-drawn standard normals
  (one per cell for the photons, one per cell for the readout), which the driver draws per
  observation from keyed numpy streams (``fullsim.mission.rng.stream``).  Every output element is a
  deterministic function of its own (mean, normal) pair, so results are bit-identical whatever
  the batch composition or order (CPU).  The Poisson variate is the exact inverse CDF of the
  Poisson law at u = Φ(z): k = min{k : P(X <= k) >= Φ(z)}, computed by an asymptotic expansion
  whose error is bounded (see :func:`poisson_from_normal`) and confirmed by exact incomplete-gamma
  evaluations wherever the bound cannot decide the integer.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from fullsim.compiled import fused, fused_enabled

__all__ = [
    "bin_wavelengths_m",
    "pzt_cells_m",
    "cell_sinc",
    "counts_per_cell",
    "coadd_count",
    "expected_counts",
    "poisson_from_normal",
    "noisy_counts",
]

# Relative tolerance of the co-add count: 30 / F₀ lands on an integer at whole magnitude steps
# (m = 12 gives exactly 100) and a rounding error of one ulp must not add a ramp.
_COADD_RTOL = 1e-9

# Error bound of the four-term expansion of the continuous Poisson quantile (see
# poisson_from_normal): |x_approx − x| <= 1.09 g(z) / μ^1.5, g(z) = 0.012 + 0.01 |z|³ +
# 0.0075 |z|^5, the largest ratio on a grid μ in [0.02, 1e4] (220 log-spaced points) by
# z in [−9, 9] (step 0.05) against a root-found exact quantile (the ratio falls as μ grows, as
# the expansion is asymptotic in 1/√μ).  The error is a smooth function of (μ, z); the factor
# 3 below is the safety margin, and |z| > 9 (probability 2e-19) always takes the exact path.
_QUANTILE_SAFETY = 3.0
_Z_EXPANSION_MAX = 9.0
_MAX_EXACT_ITER = 100_000
_SQRT_HALF = math.sqrt(0.5)


def bin_wavelengths_m(band_min_m: float, band_max_m: float, n_bins: int) -> np.ndarray:
    """Effective wavelengths of the spectral bins: the bin centres (model §7).

    Parameters
    ----------
    band_min_m, band_max_m : float
        Edges of the band, metres (450e-9 and 950e-9 by default).
    n_bins : int
        Number of equal-width bins (4 by default).

    Returns
    -------
    np.ndarray[n_bins]
        Bin centres, metres (512.5, 637.5, 762.5, 887.5 nm by default).
    """
    width_m = (band_max_m - band_min_m) / n_bins
    return band_min_m + width_m * (np.arange(n_bins, dtype=np.float64) + 0.5)


def pzt_cells_m(ramp_m: float = 820e-9, n_cells: int = 8) -> tuple[np.ndarray, float]:
    """Centres and width of the PZT cells of one ramp (model §7).

    The ramp runs from −ramp/2 to +ramp/2 about d_line; cell j covers
    [−ramp/2 + j Δx, −ramp/2 + (j + 1) Δx] during sub-step j, Δx = ramp / n_cells.

    Parameters
    ----------
    ramp_m : float
        PZT ramp length per millisecond, metres (820e-9).
    n_cells : int
        Cells per ramp, one per sub-step (8).

    Returns
    -------
    centres_m : np.ndarray[n_cells]
        Cell centres x̄_j, metres (−358.75 ... +358.75 nm by default).
    width_m : float
        Cell width Δx, metres (102.5 nm by default).
    """
    width_m = ramp_m / n_cells
    centres_m = -0.5 * ramp_m + width_m * (np.arange(n_cells, dtype=np.float64) + 0.5)
    return centres_m, width_m


def cell_sinc(wavelengths_m: np.ndarray | Tensor, cell_width_m: float) -> np.ndarray:
    """Fringe-contrast loss of integrating over one cell, sinc(π Δx / λ), per bin.

    Parameters
    ----------
    wavelengths_m : array[n_bins]
        Bin wavelengths, metres.
    cell_width_m : float
        Cell width Δx, metres.

    Returns
    -------
    np.ndarray[n_bins]
        sin(u) / u with u = π Δx / λ (np.sinc is the normalised sinc, sin(πx)/(πx)).
    """
    lam = np.asarray(wavelengths_m, dtype=np.float64)
    return np.sinc(cell_width_m / lam)


def counts_per_cell(
    mag: float | np.ndarray | Tensor, counts_mag7: float = 30.0
) -> float | np.ndarray | Tensor:
    """Mean counts per spectral bin per PZT cell per millisecond, F₀ (model §7).

    F₀ = counts_mag7 × 10^(−0.4 (m − 7)); 30 at 7th magnitude (960 counts per ms over 32 cells).

    Parameters
    ----------
    mag : float, array or Tensor
        R magnitude.
    counts_mag7 : float
        F₀ of a 7th-magnitude star, counts per bin per cell per ms.
    """
    return counts_mag7 * 10.0 ** (-0.4 * (mag - 7.0))


def coadd_count(
    F0: float | np.ndarray | Tensor, min_counts: float = 30.0
) -> int | np.ndarray | Tensor:
    """Ramps co-added per science readout, N_co = ceil(min_counts / F₀) (model §8).

    Parameters
    ----------
    F0 : float, array or Tensor
        Counts per bin per cell per ms.
    min_counts : float
        Required expected counts per cell per readout (30).

    Returns
    -------
    int, np.ndarray[int64] or Tensor[int64]
        N_co >= 1 (100 for a 12th-magnitude star, 1 at 7th magnitude and brighter).

    Notes
    -----
    A relative tolerance of 1e-9 keeps an exact ratio (30 / 0.3) from gaining a ramp by rounding.
    """
    if isinstance(F0, Tensor):
        ratio = min_counts / F0
        return torch.clamp(torch.ceil(ratio * (1.0 - _COADD_RTOL)), min=1).to(torch.int64)
    ratio = min_counts / np.asarray(F0, dtype=np.float64)
    n = np.maximum(np.ceil(ratio * (1.0 - _COADD_RTOL)), 1).astype(np.int64)
    return int(n) if n.ndim == 0 else n


def expected_counts(
    delta_m: Tensor,
    F0: Tensor,
    visibility: Tensor | np.ndarray,
    wavelengths_m: Tensor | np.ndarray,
    cell_centres_m: Tensor | np.ndarray,
    cell_width_m: float,
) -> Tensor:
    """Expected counts of every bin and cell of one ramp (model §7).

    Parameters
    ----------
    delta_m : Tensor[B, n_cells], float64
        Residual delay δ_j = d_geometric − d_line at the midpoint of sub-step j, metres.
    F0 : Tensor[B], float64
        Counts per bin per cell for this ramp (per ms), the star's F₀.
    visibility : Tensor or array, [n_bins] or [B, n_bins]
        Fringe visibility V_i of each bin (1 for an unresolved star and an ideal instrument).
    wavelengths_m : Tensor or array [n_bins]
        Bin wavelengths λ_i, metres.
    cell_centres_m : Tensor or array [n_cells]
        Cell centres x̄_j, metres.
    cell_width_m : float
        Cell width Δx, metres.

    Returns
    -------
    Tensor[B, n_bins, n_cells], float64
        F_ij = F₀ [1 + V_i sinc(π Δx / λ_i) cos(2π (x̄_j + δ_j) / λ_i)], counts.
    """
    dev = delta_m.device
    lam = torch.as_tensor(wavelengths_m, dtype=torch.float64, device=dev)
    xbar = torch.as_tensor(cell_centres_m, dtype=torch.float64, device=dev)
    vis = torch.as_tensor(visibility, dtype=torch.float64, device=dev)
    k = (2.0 * math.pi) / lam
    # torch.sinc is the normalised sinc, sin(πx)/(πx), so x = Δx/λ.
    contrast = (vis * torch.sinc(cell_width_m / lam)).unsqueeze(-1)  # [(B,) n_bins, 1]
    phase = k[:, None] * (xbar + delta_m).unsqueeze(1)  # [B, n_bins, n_cells]
    return F0[:, None, None] * (1.0 + contrast * torch.cos(phase))


def _poisson_exact(k: Tensor, mu: Tensor, z: Tensor) -> Tensor:
    """Settle k = min{k >= 0 : P(X <= k) >= Φ(z)} exactly, stepping from a start k by ±1.

    ``k``, ``mu``, ``z`` are 1-D.  P(X <= k) = Q(k + 1, μ) and P(X > k) = P(k + 1, μ)
    (regularised incomplete gamma functions); the comparison is made in the tail that keeps
    precision: the lower one against Φ(z) for z <= 0, the upper one against Φ(−z) for z > 0.
    The upper tail is compared as −P(k + 1, μ) against −Φ(−z), so both tails take the same
    comparisons (negation is exact), and the neighbour k − 1 is reached by removing pmf(k).
    The lower-tail elements are put first, so each incomplete gamma function is evaluated on a
    contiguous slice of its own elements only.  The first step fixes each element's direction,
    so the search ends even where rounding makes two neighbouring decisions disagree (within
    ~1e-16 of a CDF value); only the elements that moved are evaluated again (about 5 % of
    them take a second step).
    """
    upper = z > 0
    order = torch.cat([(~upper).nonzero().squeeze(1), upper.nonzero().squeeze(1)])
    n_low = int(order.numel() - int(upper.sum()))
    mu_o = mu.index_select(0, order)
    # Φ through erfc (torch.special.ndtr underflows to 0 below z ≈ −8): Φ(z) for z <= 0 and
    # Φ(−z) for z > 0 are both erfc(|z| / √2) / 2.
    target = 0.5 * torch.special.erfc(torch.abs(z.index_select(0, order)) * _SQRT_HALF)
    target[n_low:] = -target[n_low:]
    out = k.index_select(0, order)
    kk, m, tg, n_l, idx, direction = out, mu_o, target, n_low, None, None
    for _ in range(_MAX_EXACT_ITER):
        kp1 = kk + 1.0
        pmf = torch.exp(torch.xlogy(kk, m) - m - torch.lgamma(kp1))
        c = torch.cat(
            [
                torch.special.gammaincc(kp1[:n_l], m[:n_l]),
                -torch.special.gammainc(kp1[n_l:], m[n_l:]),
            ]
        )
        up = ~(c >= tg)
        down = (c - pmf >= tg) & (kk > 0)
        if direction is None:
            direction = up.to(torch.int8) - down.to(torch.int8)
            moving = direction != 0
        else:
            d = direction[idx]
            moving = (up & (d > 0)) | (down & (d < 0))
        sel = moving.nonzero().squeeze(1)
        if sel.numel() == 0:
            res = torch.empty_like(out)
            res[order] = out
            return res
        n_l = int((sel < n_l).sum())
        idx = sel if idx is None else idx[sel]
        out[idx] += direction[idx].to(out.dtype)
        kk, m, tg = out[idx], mu_o[idx], target[idx]
    raise RuntimeError("Poisson inversion did not converge")  # pragma: no cover


def poisson_from_normal(mean: Tensor, z: Tensor) -> Tensor:
    """Exact Poisson variates by inversion of the Poisson CDF at u = Φ(z).

    Parameters
    ----------
    mean : Tensor[...], float64
        Poisson means (counts, >= 0; negative values are treated as 0).
    z : Tensor[...], float64
        Standard normal deviates, same shape, drawn by the caller.

    Returns
    -------
    Tensor[...], float64
        k = min{k >= 0 : P(X <= k) >= Φ(z)}, integer-valued.  With z ~ N(0, 1), k ~ Poisson(mean)
        exactly; each element depends only on its own (mean, z).

    Notes
    -----
    P(X <= k) = Q(k + 1, μ), the regularised upper incomplete gamma function, so k = floor(x)
    with x the continuous solution of Q(x, μ) = Φ(z).  Its asymptotic expansion in 1/√μ
    (Temme's uniform expansion, equivalently the Cornish-Fisher inversion of the gamma
    quantile) is::

        x ≈ μ + √μ z + (z² + 2)/6 − (z³ + 2z)/(72 √μ) + (z⁴/270 + 7z²/810 − 8/405)/μ

    with an error below g(z)/μ^1.5 (see ``_QUANTILE_SAFETY``).  Wherever x lies within three
    times that bound of an integer (about 2 % of the cells of a 30-count fringe, every cell
    below μ ≈ 0.2), the integer is settled by exact incomplete-gamma CDF comparisons.
    """
    # The expansion and the integer it decides, elementwise over every cell: one fused loop
    # where the kernels are compiled (fullsim.compiled), the same bits either way.
    first = _first_guess_fused if fused_enabled(mean) else _first_guess
    k, unsure = first(mean, z)
    # One flat index (index_select) for the unsure cells: a tuple of per-axis indices costs
    # several times more per gathered element.
    idx = unsure.reshape(-1).nonzero().squeeze(1)
    if idx.numel():
        # The expansion again on the unsure cells only (elementwise: the same bits as on the
        # whole tensor).  Start the search at floor(x) where the bound puts it within one step
        # of the answer; elsewhere (small μ, far tails) from the first two terms, whose error
        # stays within a few steps for every μ (the 1/√μ and 1/μ terms diverge as μ -> 0).
        z_u = z.reshape(-1).index_select(0, idx)
        mu_u, x_u, margin_u = _expansion(mean.reshape(-1).index_select(0, idx), z_u)
        coarse = mu_u + z_u * torch.sqrt(mu_u) + (z_u * z_u + 2.0) / 6.0
        near = (margin_u < 0.5) & (torch.abs(z_u) <= _Z_EXPANSION_MAX)
        start = torch.floor(torch.clamp(torch.where(near, x_u, coarse), min=0.0))
        k = k.reshape(-1).index_copy(0, idx, _poisson_exact(start, mu_u, z_u)).view(k.shape)
    return k


def _expansion(mean: Tensor, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """μ = max(mean, 0), the expansion x of :func:`poisson_from_normal` and its margin (three
    times its error bound, plus the rounding of x itself for very large μ): elementwise."""
    mu = torch.clamp(mean, min=0.0)
    inv_rs = torch.rsqrt(mu)
    inv_mu = inv_rs * inv_rs
    z2 = z * z
    # Products and sums as separate operations, not torch.addcmul: eager addcmul is a fused
    # multiply-add on the CPU (one rounding) and compiled code is not (fullsim.compiled).  The
    # integers do not depend on it: a last-bit change of x or of the margin can only move a
    # cell between the sure and the unsure side where both give the exact quantile (or start
    # the search across a CDF tie within rounding, ~1e-16).
    x = mu + z * (mu * inv_rs)
    x = x + (z2 + 2.0) * (1.0 / 6.0 - z * inv_rs / 72.0)
    x = x + (z2 * (z2 / 270.0 + 7.0 / 810.0) - 8.0 / 405.0) * inv_mu
    g = (0.012 * _QUANTILE_SAFETY) + torch.abs(z) * z2 * (
        (0.01 * _QUANTILE_SAFETY) + (0.0075 * _QUANTILE_SAFETY) * z2
    )
    margin = mu * 1e-14 + g * (inv_mu * inv_rs)
    return mu, x, margin


def _first_guess(mean: Tensor, z: Tensor) -> tuple[Tensor, Tensor]:
    """floor(x) of the expansion and where the bound cannot decide it (``unsure``, bool):
    elementwise, so :func:`fullsim.compiled.fused` compiles it."""
    _, x, margin = _expansion(mean, z)
    k = torch.floor(x)
    dist = 0.5 - torch.abs(x - k - 0.5)
    # NaN (μ = 0 makes the expansion 0/0) fails the comparison, so such cells are unsure.  The
    # bound also implies k >= 0 whenever dist > margin, since the exact x is positive.
    unsure = ~(dist > margin) | (torch.abs(z) > _Z_EXPANSION_MAX)
    return k, unsure


def _first_guess_f64(mean: Tensor, z: Tensor) -> tuple[Tensor, Tensor]:
    """:func:`_first_guess` with ``unsure`` as 0.0 / 1.0: inductor's CPU code stores a bool
    (or int8) result ~15x slower than a float64 one (measured, torch 2.13), eager the reverse."""
    k, unsure = _first_guess(mean, z)
    return k, unsure.to(torch.float64)


_first_guess_fused = fused(_first_guess_f64)


def noisy_counts(
    expected: Tensor,
    photon_z: Tensor | None,
    readout_z: Tensor | None,
    readout_sigma_counts: float,
    n_reads: float | Tensor = 1.0,
    photon: bool = True,
    readout: bool = True,
) -> Tensor:
    """Photon and readout noise of one readout (model §8, WHPERT's detector part).

    Parameters
    ----------
    expected : Tensor[B, ...], float64
        Expected (co-added) counts of every cell of the readout.
    photon_z, readout_z : Tensor, same shape as ``expected``, or None
        Pre-drawn standard normal deviates for the photon and the readout noise (may be None
        when the corresponding switch is off).
    readout_sigma_counts : float
        Readout noise per cell per detector read, counts (3).
    n_reads : float or Tensor[B]
        Detector reads summed into each cell of this readout: 1 for on-chip co-adding (the
        default choice), N_co for digital co-adding of 1 ms reads.  Readout variance
        n_reads σ_r² per cell.
    photon, readout : bool
        Switches of the two noise sources.

    Returns
    -------
    Tensor[B, ...], float64
        Poisson(expected) (integers) plus N(0, n_reads σ_r²); ``expected`` itself when both
        switches are off.
    """
    counts = poisson_from_normal(expected, photon_z) if photon else expected
    if readout and readout_sigma_counts > 0.0:
        n = torch.as_tensor(n_reads, dtype=torch.float64, device=expected.device)
        if n.ndim == 1:
            n = n.reshape(n.shape + (1,) * (expected.ndim - 1))
        counts = counts + readout_sigma_counts * torch.sqrt(n) * readout_z
    return counts
