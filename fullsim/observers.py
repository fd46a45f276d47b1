"""Observers of the 1 kHz loop: what the studies and the calibration record beside the delays.

In: the quantities the loop of :mod:`fullsim.run` forms each millisecond and at each science
readout.  Out: extra tables or arrays on the :class:`fullsim.batch.BatchResult`.  The loop
itself never branches on what is recorded: it calls every observer at three points (a guide
millisecond, a science millisecond, a completed readout) and once at the end.

- :class:`LoopObserver` — the interface (every hook does nothing).
- :class:`Diagnostics` — per-readout, closure and sample-fringe tables (``--diagnostics``,
  the feed-forward study, model §15.3).
- :class:`ErrorRecorder` — the errors against truth of the measured guide delays at every
  integration millisecond and of the measured science delay at every readout (the white-light
  calibration, model §14).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
import torch
from torch import Tensor

if TYPE_CHECKING:  # annotations only: fullsim.run imports this module
    from fullsim.batch import BatchResult
    from fullsim.run import LoopConstants, ScienceState

__all__ = ["LoopObserver", "Diagnostics", "ErrorRecorder"]


class LoopObserver:
    """Hooks of the 1 kHz loop; subclasses record what they need (every hook is optional).

    Tensors have the batch first; delays in metres.
    """

    def start(self, loop: LoopConstants) -> None:
        """Called once before the first millisecond (allocate per-batch arrays here)."""

    def guide_ms(self, rel: int, d_guide_m: Tensor, d_geo_m: Tensor) -> None:
        """Integration millisecond ``rel`` (1-based): measured guide delays ``[B, 2]``, true
        delays ``[B, S, 3]`` at the sub-steps (science, guide A, guide B)."""

    def science_ms(
        self, act: Tensor, line_meas_m: Tensor, d_line_m: Tensor, d_exp_m: Tensor, closure_m: Tensor
    ) -> None:
        """A millisecond of science integration; ``act[B]`` is 1 where it counts, else 0."""

    def readout(
        self, idx: Tensor, ro: Tensor, nco: Tensor, dd_sci_m: Tensor, counts: Tensor,
        sci: ScienceState,
    ) -> None:  # fmt: skip
        """Readouts ``ro`` of observations ``idx`` completed (before the accumulators reset)."""

    def finish(self, result: BatchResult, loop: LoopConstants, sci: ScienceState) -> None:
        """Called once after the last millisecond with the batch's result."""


class Diagnostics(LoopObserver):
    """Per-readout, closure and sample-fringe tables of a batch (``BatchResult.readouts``...)."""

    def start(self, loop: LoopConstants) -> None:
        B, R, dev = loop.B, loop.R_max, loop.device
        nan = dict(dtype=torch.float64, device=dev)
        self.d_wl, self.d_wl_true, self.d_meas, self.d_exp_ro, self.clos_ro = (
            torch.full((B, R), torch.nan, **nan) for _ in range(5)
        )
        self.mid_ro = torch.as_tensor(loop.n_ro // 2, device=dev)
        self.fringe_counts = torch.zeros(B, loop.n_bins, loop.n_sub, **nan)
        self.acc_line, self.acc_exp, self.acc_clos = (torch.zeros(B, **nan) for _ in range(3))

    def science_ms(self, act, line_meas_m, d_line_m, d_exp_m, closure_m) -> None:
        self.acc_clos += closure_m * act
        self.acc_line += line_meas_m[:, 0] * act
        self.acc_exp += d_exp_m * act

    def readout(self, idx, ro, nco, dd_sci_m, counts, sci) -> None:
        self.d_wl[idx, ro] = dd_sci_m
        self.d_wl_true[idx, ro] = sci.acc_delta[idx] / nco
        self.d_meas[idx, ro] = self.acc_line[idx] / nco + dd_sci_m
        self.d_exp_ro[idx, ro] = self.acc_exp[idx] / nco
        self.clos_ro[idx, ro] = self.acc_clos[idx] / nco
        is_mid = self.mid_ro[idx] == ro
        if bool(is_mid.any()):
            self.fringe_counts[idx[is_mid]] = counts[is_mid]
        for acc in (self.acc_line, self.acc_exp, self.acc_clos):
            acc[idx] = 0.0

    def finish(self, result, loop, sci) -> None:
        su = loop.setup
        result.readouts, result.closure, result.fringes = diagnostic_tables(
            su.obs_ids,
            su.rows_true["t_start_s"].to_numpy(np.float64),
            loop.n_co,
            loop.n_ro,
            {
                "dreg_m": sci.dreg,
                "resid_wl_m": self.d_wl,
                "resid_true_m": self.d_wl_true,
                "d_meas_m": self.d_meas,
                "d_expected_m": self.d_exp_ro,
                "lock_lost": sci.lost_ro,
            },
            self.clos_ro,
            self.fringe_counts,
        )


class ErrorRecorder(LoopObserver):
    """Errors against truth of the measured guide and science delays (``BatchResult.extra``).

    ``extra["guide_err_m"]`` ``[B, integ_ms, 2]`` (every integration millisecond),
    ``extra["sci_err_m"]`` ``[B, R]`` (every science readout: delay-line metrology error plus
    fringe residual), ``extra["n_coadd"]`` and ``extra["n_ro"]``.
    """

    def start(self, loop: LoopConstants) -> None:
        B, dev = loop.B, loop.device
        self.guide_err = torch.zeros(B, loop.setup.integ_ms, 2, dtype=torch.float64, device=dev)
        self.sci_err = torch.full((B, loop.R_max), torch.nan, dtype=torch.float64, device=dev)
        self.acc_lerr = torch.zeros(B, dtype=torch.float64, device=dev)

    def guide_ms(self, rel, d_guide_m, d_geo_m) -> None:
        self.guide_err[:, rel - 1] = d_guide_m - d_geo_m[:, :, 1:].mean(1)

    def science_ms(self, act, line_meas_m, d_line_m, d_exp_m, closure_m) -> None:
        self.acc_lerr += (line_meas_m[:, 0] - d_line_m[:, 0]) * act

    def readout(self, idx, ro, nco, dd_sci_m, counts, sci) -> None:
        self.sci_err[idx, ro] = (self.acc_lerr[idx] - sci.acc_delta[idx]) / nco + dd_sci_m
        self.acc_lerr[idx] = 0.0

    def finish(self, result, loop, sci) -> None:
        result.extra.update(
            guide_err_m=self.guide_err.cpu().numpy(),
            sci_err_m=self.sci_err.cpu().numpy(),
            n_coadd=loop.n_co,
            n_ro=loop.n_ro,
        )


def diagnostic_tables(obs_ids, t_start, n_co, n_ro, per_readout, clos, fringe_counts):
    """Per-readout, closure and fringe tables for the studies (``--diagnostics``)."""
    cols = {k: v.cpu().numpy() for k, v in per_readout.items()}
    clos, fc = clos.cpu().numpy(), fringe_counts.cpu().numpy()
    nb, nc = fc.shape[1:]
    bins, cells = np.meshgrid(np.arange(nb), np.arange(nc), indexing="ij")
    rows, crow, frow = [], [], []
    for b, o in enumerate(obs_ids):
        n = int(n_ro[b])
        k = np.arange(n)
        # Readout mid-time: integration start + (k + 1/2) N_co ms.
        t = t_start[b] + (k + 0.5) * n_co[b] * 1e-3
        ids = np.full(n, o, np.int64)
        rows.append(
            pd.DataFrame(
                {"obs_id": ids, "readout": k, "t_s": t, **{c: v[b, :n] for c, v in cols.items()}}
            )
        )
        crow.append(pd.DataFrame({"obs_id": ids, "readout": k, "t_s": t,
                                  "closure_rms_m": clos[b, :n]}))  # fmt: skip
        frow.append(
            pd.DataFrame(
                {
                    "obs_id": np.full(nb * nc, o, np.int64),
                    "readout": np.full(nb * nc, n // 2, np.int64),
                    "bin": bins.ravel(),
                    "cell": cells.ravel(),
                    "counts": fc[b].ravel(),
                }
            )
        )
    return (
        pd.concat(rows, ignore_index=True),
        pd.concat(crow, ignore_index=True),
        pd.concat(frow, ignore_index=True),
    )
