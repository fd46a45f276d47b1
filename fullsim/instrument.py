"""The instrument of WHITE and FRING (model §7, §9), built once from the configuration.

In: the ``instrument``, ``errors`` and ``fringe`` sections of a configuration.  Out: an
:class:`Instrument` holding the spectral bins, the PZT cells, the visibilities, the photometry
and the fringe estimator's noise model and options, with the fit matrices on any device.  Every
user of fringes (the 1 kHz loop, the white-light bias study, the feed-forward study's sample
fringes) builds its fringes from this one object, so none can drift from the others.

FRING's noise model is the detector's: with photon or readout noise switched off in
``errors``, that source drops out of the bias corrections and the weights (else they would
correct a bias that is not there).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from fullsim.fring import FitMatrices, FringeEstimate, estimate_fringes, fit_matrices
from fullsim.mission.config import Config
from fullsim.white import bin_wavelengths_m, coadd_count, counts_per_cell, pzt_cells_m

__all__ = ["Instrument"]


@dataclass(frozen=True)
class Instrument:
    """Spectral bins, PZT cells, photometry and the fringe estimator of one configuration.

    Attributes
    ----------
    wavelengths_m : ndarray[n_bins]
        Effective wavelength of each spectral bin (its centre), m.
    cell_centres_m : ndarray[n_cells]
        PZT cell centres x̄_j about the delay-line setting, m.
    cell_width_m : float
        PZT travel per cell Δx, m.
    visibility : ndarray[n_bins]
        True fringe visibility per bin.
    counts_mag7 : float
        F₀ of a 7th-magnitude star, counts per bin per cell per ms.
    min_counts : float
        Expected counts per cell required of a science readout (sets N_co).
    readout_sigma_counts : float
        Detector readout noise per cell per read, counts (applied when ``readout``).
    photon, readout : bool
        Whether photon (Poisson) and readout noise are simulated.
    bias_correction : bool
        Whether FRING applies its low-light bias corrections.
    lock_chi2_threshold : float
        FRING's lock-loss χ² threshold.
    """

    wavelengths_m: np.ndarray
    cell_centres_m: np.ndarray
    cell_width_m: float
    visibility: np.ndarray
    counts_mag7: float
    min_counts: float
    readout_sigma_counts: float
    photon: bool
    readout: bool
    bias_correction: bool
    lock_chi2_threshold: float

    @classmethod
    def from_config(cls, cfg: Config) -> Instrument:
        """The instrument of a resolved configuration."""
        ins, e, fr = cfg.instrument, cfg.errors, cfg.fringe
        xbar, width = pzt_cells_m(ins.pzt_ramp_m, ins.substeps)
        return cls(
            wavelengths_m=bin_wavelengths_m(ins.band_min_m, ins.band_max_m, ins.n_bins),
            cell_centres_m=xbar,
            cell_width_m=width,
            visibility=np.asarray(ins.visibility, dtype=np.float64),
            counts_mag7=ins.counts_per_cell_mag7,
            min_counts=ins.science_min_counts_per_cell,
            readout_sigma_counts=ins.readout_sigma_counts,
            photon=e.photon,
            readout=e.readout,
            bias_correction=fr.bias_correction,
            lock_chi2_threshold=fr.lock_chi2_threshold,
        )

    @property
    def n_bins(self) -> int:
        return len(self.wavelengths_m)

    @property
    def n_cells(self) -> int:
        return len(self.cell_centres_m)

    def counts_per_cell(self, mag):
        """F₀ (counts per bin per cell per ms) of magnitudes ``mag``."""
        return counts_per_cell(mag, self.counts_mag7)

    def coadd_count(self, f0):
        """Ramps co-added per science readout, N_co = ceil(min_counts / F₀)."""
        return coadd_count(f0, self.min_counts)

    def matrices(self, device: torch.device | str | None = None) -> FitMatrices:
        """FRING's fit matrices on ``device``."""
        return fit_matrices(self.wavelengths_m, self.cell_centres_m, self.cell_width_m, device)

    def fit_options(self, **overrides: Any) -> dict[str, Any]:
        """Keyword options of :func:`fullsim.fring.estimate_fringes` for this detector."""
        opts = dict(
            readout_sigma_counts=self.readout_sigma_counts if self.readout else 0.0,
            photon_noise=self.photon,
            bias_correction=self.bias_correction,
            lock_chi2_threshold=self.lock_chi2_threshold,
        )
        opts.update(overrides)
        return opts

    def estimate(self, counts: Tensor, mats: FitMatrices, **overrides: Any) -> FringeEstimate:
        """Fit the fringes of ``counts[B, n_bins, n_cells]`` with this detector's noise model."""
        return estimate_fringes(counts, mats, **self.fit_options(**overrides))
