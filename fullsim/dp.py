"""Step 5, DP (model §6, 10): feed-forward predictor, delay-line emulation and regularisation.

The structure, baseline and attitude kernels of DP steps 1-4 are in :mod:`fullsim.structure`;
this module holds what runs around them each step (both fidelities use it unchanged):

- :class:`Predictor` — the linear window predictor of model §6 for any number of channels: every
  W ms the means of the last two complete windows (centres t₁ < t₂) are extrapolated linearly
  for the next W ms; before two windows exist the latest value is held.
- :class:`DelayLines` — the delay-line setting d_line = d_pred − d_bias with the fringe
  acquisition of model §6 (placed at the true delay plus N(0, 25 nm) in the first millisecond of
  the lock; d_bias fixed at the first fed-forward millisecond).
- :func:`regularised_delay` — d_reg = ⟨d_line,meas⟩ + δd + B_reg·S_cat − ⟨d_expected⟩.
- :func:`average_readouts` — the reported delay and its formal error over the good readouts.
- :class:`Processing` — DP steps 1–4 each step with their state: structure, baselines,
  attitude and the expected science delay (kernels in :mod:`fullsim.structure`).

In: per-millisecond tensors ``[B, C]``.  Out: predictions, settings and delays ``[B, C]``.
Times are milliseconds from the start of the simulated span (small numbers keep precision).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor

from fullsim.mission.spacecraft import small_rotation
from fullsim.structure import AttitudeSolver, StructureSolver, baselines, expected_delay

if TYPE_CHECKING:  # annotations only: fullsim.batch imports this module
    from fullsim.batch import BatchSetup

__all__ = ["Predictor", "DelayLines", "regularised_delay", "average_readouts", "Processing"]

# Attitude weights: a nominal guide-delay error (the system is square, 2 guides + roll for 3
# angles, so the weights only matter if a measurement is added).
_SIGMA_GUIDE_M = 5e-9


class Predictor:
    """Linear two-window predictor (model §6), batched over observations and channels.

    Parameters
    ----------
    batch, channels : int
        Shape ``[B, C]`` of the predicted quantity.
    window_ms : int
        Window length W, milliseconds.
    device : torch.device
    """

    def __init__(self, batch: int, channels: int, window_ms: int, device) -> None:
        z = torch.zeros(batch, channels, dtype=torch.float64, device=device)
        self.window_ms = int(window_ms)
        self.acc = z.clone()
        self.count = 0
        self.latest = z.clone()
        self.m1 = z.clone()
        self.m2 = z.clone()
        self.c1 = 0.0
        self.c2 = 0.0
        self.n_windows = 0
        self.have_value = False

    def update(self, value: Tensor, ms: int) -> None:
        """Add the value of millisecond ``ms`` (the windows are aligned to ``ms = 0``)."""
        self.acc = self.acc + value
        self.count += 1
        self.latest = value
        self.have_value = True
        if self.count == self.window_ms:
            self.m1, self.c1 = self.m2, self.c2
            self.m2 = self.acc / self.window_ms
            # Centre of the window [ms − W + 1, ms] in millisecond-centre time.
            self.c2 = ms + 1.0 - 0.5 * self.window_ms
            self.n_windows += 1
            self.acc = torch.zeros_like(self.acc)
            self.count = 0

    def predict(self, t_ms: float) -> Tensor:
        """Prediction at time ``t_ms`` (ms from the span start), ``[B, C]``."""
        if not self.have_value:
            raise RuntimeError("the predictor has no value yet")
        if self.n_windows < 2:
            return self.latest
        slope = (self.m2 - self.m1) / (self.c2 - self.c1)
        return self.m1 + (t_ms - self.c1) * slope


class DelayLines:
    """Delay-line settings with fringe acquisition (model §6) for ``C`` interferometers.

    Call :meth:`acquire` in the first millisecond of the lock, then :meth:`set` with the
    predictor's value in every later millisecond; the first call of :meth:`set` fixes d_bias.
    """

    def __init__(self) -> None:
        self.bias: Tensor | None = None
        self.first: Tensor | None = None

    def acquire(self, true_delay_m: Tensor, offset_m: Tensor) -> Tensor:
        """Setting of the first millisecond: the true delay plus the acquisition offset."""
        self.first = true_delay_m + offset_m
        self.bias = None
        return self.first

    def set(self, predicted_m: Tensor) -> Tensor:
        """Setting d_line = d_pred − d_bias; d_bias = d_pred − first setting on the first call."""
        if self.first is None:
            raise RuntimeError("acquire() must come first")
        if self.bias is None:
            self.bias = predicted_m - self.first
        return predicted_m - self.bias


def regularised_delay(
    mean_line_minus_expected_m: Tensor, delta_wl_m: Tensor, breg_dot_scat_m: Tensor
) -> Tensor:
    """d_reg = ⟨d_line,meas⟩ + δd_white_light + B_reg·S_catalog − ⟨d_expected⟩ (model §10).

    The caller accumulates ⟨d_line,meas − d_expected⟩ millisecond by millisecond: the two
    large terms (~1 m) are differenced before they are summed, so the result keeps picometre
    resolution; the white-light residual (nm) and the regularisation reference (m) are added
    last.

    Parameters
    ----------
    mean_line_minus_expected_m : Tensor[...]
        Mean over the readout of the measured delay-line length minus the expected delay, m.
    delta_wl_m : Tensor[...]
        White-light residual delay of the readout, m.
    breg_dot_scat_m : Tensor[...]
        B_reg·S_catalog, m.
    """
    return breg_dot_scat_m + (mean_line_minus_expected_m + delta_wl_m)


def average_readouts(d_reg_m: Tensor, good: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Reported delay, formal error and count over the good readouts (model §10).

    Parameters
    ----------
    d_reg_m : Tensor[B, R]
        Regularised delays of the readouts, metres (anything where ``good`` is False).
    good : Tensor[B, R], bool
        Readouts to use (taken, not lost in a lock loss).

    Returns
    -------
    delay_m, sigma_m : Tensor[B]
        Mean of the good d_reg and std(d_reg, ddof=1)/√n (NaN where n < 2).
    n : Tensor[B], int64
    """
    g = good.to(torch.float64)
    n = g.sum(-1)
    # Average the offsets from the first good readout: d_reg ~ 1 m, its scatter ~ nm.  (The
    # first good one, not readout 0: a lost readout may hold anything, NaN included.)
    first = torch.argmax(good.to(torch.int8), dim=-1, keepdim=True)
    ref = torch.where(good.any(-1, keepdim=True), d_reg_m.gather(-1, first), 0.0)
    dev = torch.where(good, d_reg_m - ref, 0.0)
    mean_dev = dev.sum(-1) / n
    var = (torch.where(good, dev - mean_dev[:, None], 0.0) ** 2).sum(-1) / (n - 1)
    sigma = torch.sqrt(var / n)
    sigma = torch.where(n >= 2, sigma, torch.nan)
    return ref[:, 0] + mean_dev, sigma, n.to(torch.int64)


class Processing:
    """DP steps 1–4 (model §10) with their state: structure, baselines, attitude, d_expected.

    Parameters
    ----------
    setup : fullsim.batch.BatchSetup
        The batch (its geometry, device, size and catalog directions are read).
    sigma_roll_rad : float
        Roll measurement error used for the attitude weights (> 0).
    """

    def __init__(self, setup: BatchSetup, sigma_roll_rad: float) -> None:
        self.setup = setup
        self.solver = StructureSolver(setup.geometry, device=setup.device)
        self.state = self.solver.init(setup.B)
        self.angles = torch.zeros(setup.B, 3, dtype=torch.float64, device=setup.device)
        self.attitude = AttitudeSolver([_SIGMA_GUIDE_M] * 2, sigma_roll_rad, device=setup.device)
        self.gain = None
        self.first = True

    def step(
        self, gauge_meas_m: Tensor, guide_meas_m: Tensor, roll_meas_rad: Tensor
    ) -> tuple[Tensor, Tensor]:
        """One step of processing.

        Parameters
        ----------
        gauge_meas_m : Tensor[B, 38]
            Measured gauge lengths, m.
        guide_meas_m : Tensor[B, 2]
            Measured guide delays (delay-line metrology + white-light residual), m.
        roll_meas_rad : Tensor[B]
            Roll measurement, rad.

        Returns
        -------
        d_expected_m : Tensor[B]
            Expected science delay (R B_science)·S_catalog, m.
        closure_rms_m : Tensor[B]
            Structure closure RMS, m.
        """
        # A few iterations from the design table in the first step; one per step afterwards.
        n_iter = 3 if self.first else 1
        self.state, pos, closure = self.solver.step(self.state, gauge_meas_m, n_iter=n_iter)
        base = baselines(pos, self.setup.geometry)  # [B, 3, 3]
        s_cat = self.setup.s_cat_body
        # Attitude: Gauss-Newton in the first step, then one iteration per step with the gain
        # frozen there (the Jacobian moves by ~1e-5 relative over the arcsecond rocking, so the
        # iteration contracts by ~1e-5 and tracks the solution to ~1e-14 rad).
        att = self.attitude.solve(
            s_cat[:, 1:], base[:, 1:], guide_meas_m, roll_meas_rad,
            angles0_rad=self.angles, n_iter=n_iter, gain=self.gain,
        )  # fmt: skip
        self.angles = att.angles_rad
        if self.first:
            self.gain = self.attitude.gain(s_cat[:, 1:], base[:, 1:], self.angles)
        self.first = False
        return expected_delay(att.rotation, base[:, 0], s_cat[:, 0]), closure

    def step_block(
        self, gauge_meas_m: Tensor, guide_meas_m: Tensor, roll_meas_rad: Tensor, n_iter: int = 2
    ) -> tuple[Tensor, Tensor]:
        """DP steps 1–4 for k steps at once (the surrogate, whose steps have no feedback).

        Every step of the block is solved by ``n_iter`` Gauss–Newton iterations from the state
        the block starts at (the last step before it), with the structure gain and the frozen
        attitude gain of :meth:`step`.  Those iterations contract by ~10⁻⁴ (structure: the
        design gain against the as-built Jacobian) and ~10⁻⁵ (attitude) while a block moves the
        solution by nanometres and microradians, so two leave nothing above 10⁻¹⁵ m; the
        one-iteration tracking of :meth:`step` lags the exact solution by ~10⁻¹³ m.  The first
        step of an observation must go through :meth:`step` (it converges from the design).

        Parameters
        ----------
        gauge_meas_m : Tensor[B, k, 38]
        guide_meas_m : Tensor[B, k, 2]
        roll_meas_rad : Tensor[B, k]
        n_iter : int
            Iterations per step from the block's starting state.

        Returns
        -------
        d_expected_m, closure_rms_m : Tensor[B, k]
        """
        if self.first:
            raise RuntimeError("the first step of an observation goes through step()")
        gain_t = self.state.gain.transpose(-1, -2)
        if gain_t.dim() != 2:
            raise ValueError("step_block needs the shared structure gain (no relinearize)")
        k = gauge_meas_m.shape[1]
        # The gauge lengths about the block's start x₀, linearised: ℓ(x₀ + y) = ℓ(x₀) + J₀ y with
        # an error |y⊥|²/2ℓ ~ 1e-18 m for the nanometre moves of a block (and one batched matmul
        # per iteration instead of a norm of every gauge at every step).
        x0 = self.state.positions_m
        jac_t = self.solver.jacobian(x0).transpose(-1, -2)  # [B, 3N, M]
        r = gauge_meas_m - self.solver.lengths(x0)[:, None]  # [B, k, M]
        y = torch.zeros(*r.shape[:2], gain_t.shape[-1], dtype=r.dtype, device=r.device)
        for _ in range(n_iter):
            y = y + (r - y @ jac_t) @ gain_t
        post = r - y @ jac_t
        closure = torch.sqrt(torch.mean(post * post, dim=-1))
        x = x0[:, None] + y.view(*y.shape[:2], *x0.shape[1:])
        self.state = self.state._replace(positions_m=x[:, -1], lengths_m=None)
        base = baselines(x, self.setup.geometry)  # [B, k, 3, 3]
        s_cat = self.setup.s_cat_body
        s_guide = s_cat[:, None, 1:]  # [B, 1, 2, 3]
        a = self.angles[:, None].expand(-1, k, -1)
        k_guide, k_roll = self.gain.guide[:, None], self.gain.roll[:, None]
        for _ in range(n_iter):
            model = ((s_guide @ small_rotation(a)) * base[:, :, 1:]).sum(-1)  # [B, k, 2]
            step = (k_guide @ (guide_meas_m - model)[..., None])[..., 0]
            a = a + (step + k_roll * (roll_meas_rad - a[..., 0])[..., None])
        self.angles = a[:, -1]
        rot = small_rotation(a)
        d_exp = ((rot @ base[:, :, 0, :, None])[..., 0] * s_cat[:, None, 0]).sum(-1)
        return d_exp, closure
