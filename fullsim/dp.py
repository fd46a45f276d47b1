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

from fullsim.compiled import fused, fused_enabled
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
    if good.shape[-1] == 0:
        # No readout completed in any observation of the batch (an integration shorter than
        # every star's co-add time): nothing to average, as for an observation with n = 0.
        nan = torch.full(n.shape, torch.nan, dtype=torch.float64, device=n.device)
        return nan, nan.clone(), n.to(torch.int64)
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


#: Below this angle the series of _cos_sin are exact to rounding (their first dropped terms,
#: x⁸/8! and x⁹/9!, are below 10⁻²⁵).
_SERIES_MAX_RAD = 1e-3


def _cos_sin(xs: tuple) -> tuple[tuple, tuple]:
    """cos x and sin x of every tensor x of ``xs``, by their Taylor series when every |x| <
    10⁻³ rad (the attitude's arcseconds; a few multiplications instead of two transcendental
    passes), else exactly: one choice of method for all of them."""
    # One host synchronisation for all of them (a device tensor's float() waits for it).
    if float(torch.stack([x.abs().max() for x in xs]).max()) >= _SERIES_MAX_RAD:
        return tuple(torch.cos(x) for x in xs), tuple(torch.sin(x) for x in xs)
    return _cos_sin_series(xs)


def _cos_sin_series(xs: tuple) -> tuple[tuple, tuple]:
    """The series of :func:`_cos_sin` (exact to rounding below :data:`_SERIES_MAX_RAD`)."""
    cos, sin = [], []
    for x in xs:
        x2 = x * x
        cos.append(1.0 + x2 * (-0.5 + x2 * (1.0 / 24.0 - x2 / 720.0)))
        sin.append(x * (1.0 + x2 * (-1.0 / 6.0 + x2 * (1.0 / 120.0 - x2 / 5040.0))))
    return tuple(cos), tuple(sin)


def _bilinear(s: tuple, cos: tuple, sin: tuple, b: tuple) -> Tensor:
    """sᵀ R(a) b for every step and star, R = R_x R_y R_z of :func:`small_rotation`, on
    component tensors.

    Parameters
    ----------
    s : tuple of three Tensor[B, G, 1]
        x, y, z of the directions (one per star, fixed over the steps).
    cos, sin : tuple of three Tensor[B, 1, k]
        Cosines and sines of (roll, pitch, yaw) at every step (:func:`_cos_sin`).
    b : tuple of three Tensor[B, G, k]
        x, y, z of the baselines, metres.

    Returns
    -------
    Tensor[B, G, k]
        (R_xᵀ s)ᵀ R_y (R_z b), metres: three plane rotations on components instead of the
        3 × 3 matrix, with the steps last (torch's batched 3 × 3 products, its reductions over
        a last axis of 3 and its elementwise loops over a last axis of 2 or 3 cost five to ten
        times their arithmetic); the same value to rounding.  Any broadcastable layout gives
        the same bits (the same operations per element).
    """
    ca, cb, cc = cos
    sa, sb, sc = sin
    sx, sy, sz = s
    bx, by, bz = b
    uy, uz = ca * sy + sa * sz, ca * sz - sa * sy  # R_xᵀ s
    vx, vy = cc * bx - sc * by, sc * bx + cc * by  # R_z b
    return sx * (cb * vx + sb * bz) + uy * vy + uz * (cb * bz - sb * vx)


def _attitude_block(cos_sin, base_ref, moves, s_cat_body, guide_meas_m, roll_meas_rad, angles,
                    gain_guide, gain_roll, n_iter: int):  # fmt: skip
    """The attitude iterations and the expected delay of :meth:`Processing.step_block`.

    Parameters
    ----------
    cos_sin : callable
        :func:`_cos_sin`, or :func:`_cos_sin_series` where the caller checks the angles.
    base_ref : Tensor[B, 3, 3]
        Baselines of the linearisation point (baseline i, component c), m.
    moves : Tensor[B, 3, 3, k]
        The structure solution's moves of the baselines at every step (i, c), m.
    s_cat_body : Tensor[B, 3, 3]
        Catalog directions of the three stars in the body frame.
    guide_meas_m : Tensor[B, k, 2]
    roll_meas_rad : Tensor[B, k]
    angles : Tensor[B, 3]
        The attitude at the start of the block, rad.
    gain_guide : Tensor[B, 3, 2]
    gain_roll : Tensor[B, 3]
        The frozen attitude gain.
    n_iter : int

    Returns
    -------
    d_expected_m : Tensor[B, k]
    angles : Tensor[B, 3]
        The attitude at the block's last step.
    """
    # Component by component with the steps last (torch vectorises its loops along the
    # last axis; a last axis of 2 or 3 runs them 5-8x slower): baselines [B, xyz, i, k],
    # directions [B, i, 1], angles [B, 1, k].
    base = base_ref.transpose(1, 2)[..., None] + moves.transpose(1, 2)  # [B, c, i, k]
    s_cat = s_cat_body[..., None]  # [B, 3, 3, 1]
    s_c = tuple(s_cat[:, :, c] for c in range(3))
    guide = guide_meas_m.transpose(1, 2)  # [B, G, k]
    roll = roll_meas_rad[:, None]  # [B, 1, k]
    a = tuple(angles[:, c, None, None] for c in range(3))  # [B, 1, 1] at the start
    k_guide, k_roll = gain_guide[..., None, None], gain_roll[..., None, None]
    for _ in range(n_iter):
        cos, sin = cos_sin(a)
        pred = _bilinear(
            tuple(v[:, 1:] for v in s_c), cos, sin, tuple(base[:, c, 1:] for c in range(3))
        )  # [B, G, k]
        res = guide - pred
        nxt = []
        for c in range(3):
            step = k_roll[:, c] * (roll - a[0])
            for g in range(res.shape[1]):
                step = step + k_guide[:, c, g] * res[:, g : g + 1]
            nxt.append(a[c] + step)
        a = tuple(nxt)
    angles_end = torch.stack([v[:, 0, -1] for v in a], dim=-1)
    cos, sin = cos_sin(a)
    d_exp = _bilinear(
        tuple(v[:, :1] for v in s_c), cos, sin, tuple(base[:, c, :1] for c in range(3))
    )[:, 0]
    return d_exp, angles_end


def _attitude(*args) -> tuple[Tensor, Tensor]:
    """:func:`_attitude_block` with :func:`_cos_sin` (the arguments after ``cos_sin``), fused
    where :func:`fullsim.compiled.fused_enabled` says so: the fused series path holds only if
    every angle it met was below the series' bound, as each :func:`_cos_sin` would have
    checked; otherwise the block is rerun eagerly, so the result is the eager one either way."""
    if fused_enabled(args[0]):
        d_exp, angles, a_max = _attitude_block_series(*args)
        if float(a_max) < _SERIES_MAX_RAD:
            return d_exp, angles
    return _attitude_block(_cos_sin, *args)


@fused
def _attitude_block_series(*args):
    """:func:`_attitude_block` by the series only, and the largest |angle| the series met
    (a 0-d tensor; the result is :func:`_attitude_block`'s if it is below the series' bound):
    pure elementwise arithmetic, so :func:`fullsim.compiled.fused` compiles it."""
    seen = []

    def cos_sin(xs):
        seen.extend(x.abs().amax() for x in xs)  # max is exact in any order
        return _cos_sin_series(xs)

    d_exp, angles = _attitude_block(cos_sin, *args)
    return d_exp, angles, torch.stack(seen).amax()


def _canonical_basis(projector: Tensor, rank: int) -> Tensor:
    """An orthonormal basis ``[M, rank]`` of a projector's range that depends only on the
    projector, not on how it was decomposed.

    A fixed generic set of directions E (E_ij = sin(0.618… · (i + 1)(j + 1)), the same on every
    machine) is projected, Π E, and orthonormalised by the thin QR with R's diagonal made
    positive: the unique such factor, so every LAPACK and device gives the same basis to
    rounding.  Raises ``ValueError`` if Π E is rank-deficient (E not generic for this Π).
    """
    n = projector.shape[0]
    i = torch.arange(1, n + 1, dtype=projector.dtype, device=projector.device)
    j = torch.arange(1, rank + 1, dtype=projector.dtype, device=projector.device)
    directions = torch.sin(0.6180339887498949 * i[:, None] * j[None, :])  # [M, rank]
    q, r = torch.linalg.qr(projector @ directions)
    diag = r.diagonal()
    if not float(diag.abs().min()) > 1e-6 * float(diag.abs().max()):
        raise ValueError(
            f"the projected directions are rank-deficient (|diag R| {diag.abs().tolist()}): "
            "no canonical basis of the residual space"
        )
    return q * torch.where(diag < 0.0, -1.0, 1.0).to(q.dtype)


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
        self._map = None
        self._block = None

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

    def _block_matrices(self, n_iter: int) -> Tensor:
        """The linear maps of :meth:`step_block`'s structure iterations, shared by the batch.

        ``n_iter`` Gauss–Newton iterations from y = 0 on linearised gauges, y ← y + (r − y Jᵀ) Gᵀ
        with the shared gain G and the Jacobian J, are y = r Mₙ with M₁ = Gᵀ and
        Mₙ₊₁ = Mₙ + Gᵀ − Mₙ Jᵀ Gᵀ; the post-fit residual is r P, P = I − Mₙ Jᵀ.  J is taken at
        the still as-built structure, which the solution stays within nanometres of: J differs
        from the Jacobian at the solution by ~10⁻¹⁰ relative, which moves the nanometre moves
        it maps by ~10⁻¹⁹ m.  Taken there, the maps are the same for every observation and
        every batch (bit-identical results whatever the batch).

        Returns
        -------
        Tensor[M, M − 3N + 6 + 9 + 1]
            [U | Mₙ S | 0]: the post-fit residual enters only through its norm, |r P|² = r P Pᵀ rᵀ,
            and P Pᵀ has eigenvalues 1 (M − 3N + 6 = 8 of them: P is the projector onto the
            residual space) and ~10⁻¹⁶ (rounding), so an orthonormal basis U of its range gives
            |r P| = |r U| (to the eigenvalues' spread about 1, ~5 × 10⁻¹² relative); Mₙ S are
            the moves of the three baselines (S: x_end − x_start of each, flattened row-major as
            ``[3, 3]``).  U is the unique basis of :func:`_canonical_basis`, not eigh's
            eigenvectors: the eigenvalue-1 cluster is degenerate, so those are an arbitrary
            rotation within it that differs between LAPACK builds and devices, and the
            surrogate's white errors, drawn in the map's coordinates, would see it.
        """
        if self.state.gain.dim() != 2:
            raise ValueError("the block maps need the shared structure gain (no relinearize)")
        x = self.setup.static.positions_m  # [N, 3], as built
        jac_t = self.solver.jacobian(x).transpose(-1, -2)  # [3N, M]
        gain_t = self.state.gain.transpose(-1, -2)  # [M, 3N]
        lin = gain_t
        for _ in range(n_iter - 1):
            lin = lin + gain_t - (lin @ jac_t) @ gain_t
        n_gauge, n_coord = gain_t.shape
        post = torch.eye(n_gauge, dtype=x.dtype, device=x.device) - lin @ jac_t
        projector = post @ post.T
        val = torch.linalg.eigvalsh(projector)
        n_resid = n_gauge - int(self.solver.n_unknowns)
        # Kept: 1 within ~5e-12 (the iterations' residual contraction); dropped: ~1e-15.
        if not (
            float((val[n_gauge - n_resid :] - 1.0).abs().max()) < 1e-6
            and float(val[: n_gauge - n_resid].abs().max()) < 1e-12
        ):
            raise ValueError(
                "the structure iterations' residual map is not a projector here (eigenvalues "
                f"of P Pᵀ: {val.tolist()}): the block form of DP does not apply"
            )
        resid = _canonical_basis(projector, n_resid)
        # Baseline selector: B = x_end − x_start with the positions flattened as [N·3].
        sel = torch.zeros(n_coord // 3, 3, 3, 3, dtype=x.dtype, device=x.device)
        idx = torch.as_tensor(self.setup.geometry.baseline_array, device=x.device)
        ar = torch.arange(3, device=x.device)
        for i in range(idx.shape[0]):
            sel[idx[i, 1], ar, i, ar] += 1.0
            sel[idx[i, 0], ar, i, ar] -= 1.0
        # A zero column makes the width even (18): torch's CPU batched products round odd-by-odd
        # edge blocks differently with the batch size, even widths give the same bits.
        pad = torch.zeros(n_gauge, 1, dtype=x.dtype, device=x.device)
        proj = torch.cat([resid, lin @ sel.reshape(n_coord, 9), pad], dim=-1)
        return proj.contiguous()

    def gauge_map(self, n_iter: int = 2) -> Tensor:
        """The linear map of measured gauges that :meth:`step_block` takes, ``[M, 18]``.

        ``n_iter`` is the number of Gauss–Newton iterations each step of a block stands for
        (:meth:`_block_matrices`); the map is the same for every observation of the batch.
        """
        if self._map is None or self._map[0] != n_iter:
            self._map = (n_iter, self._block_matrices(n_iter))
            self._block = None
        return self._map[1]

    def mapped_offset(self) -> Tensor:
        """``[B, P]``: the gauge lengths of :meth:`step_block`'s linearisation point, relative to
        the still as-built structure's and mapped by :meth:`gauge_map` (m).

        The point is the solution x_ref of the observation's first step (it converged from the
        design), taken relative to the still lengths (nanometres) so the products keep their
        precision; the caller subtracts it from the mapped measured gauges (the map is linear,
        so it may do so in any part of the measurement: the surrogate folds it into the walks'
        knots).  Valid once the first step has gone through :meth:`step`.
        """
        if self.first:
            raise RuntimeError("the linearisation point is the first step's solution: step() first")
        if self._map is None:
            raise RuntimeError("the offset is mapped by gauge_map(): call it first")
        if self._block is None:
            proj = self._map[1]
            x_ref = self.state.positions_m
            rel = self.solver.lengths(x_ref) - self.setup.static.gauge0_m
            offset = (rel[:, None] @ proj.expand(x_ref.shape[0], -1, -1))[:, 0]
            self._block = (offset, baselines(x_ref, self.setup.geometry))
        return self._block[0]

    def step_block(
        self, gauge_resid_t_m: Tensor, guide_meas_m: Tensor, roll_meas_rad: Tensor
    ) -> tuple[Tensor, Tensor]:
        """DP steps 1–4 for k steps at once (the surrogate, whose steps have no feedback).

        Every step is solved by the iterations of :meth:`gauge_map` from the solution x_ref of
        the observation's first step, with the structure gain and the frozen attitude gain of
        :meth:`step`, on gauge lengths linearised about x_ref: ℓ(x_ref + y) = ℓ(x_ref) + J y,
        with an error |y⊥|²/2ℓ ~ 10⁻¹⁸ m for the nanometre vibration and walks of an
        observation.  The structure iterations contract by ~10⁻⁴ (the design gain against the
        as-built Jacobian) and the attitude ones by ~10⁻⁵, so two leave ~10⁻¹⁶ m; the
        one-iteration tracking of :meth:`step` lags the exact solution by ~10⁻¹³ m.  The first
        step of an observation must go through :meth:`step`.

        Parameters
        ----------
        gauge_resid_t_m : Tensor[B, P, k]
            The measured gauge lengths mapped by :meth:`gauge_map`, minus
            :meth:`mapped_offset` (those of x_ref), with the steps last (m): the map is linear,
            so the caller applies it to each part of the measurement (vibration, white errors,
            walks) and sums them (the surrogate: :func:`fastsim.run._mapped_gauges`).
        guide_meas_m : Tensor[B, k, 2]
        roll_meas_rad : Tensor[B, k]

        Returns
        -------
        d_expected_m, closure_rms_m : Tensor[B, k]
        """
        if self.first:
            raise RuntimeError("the first step of an observation goes through step()")
        if self._map is None:
            raise RuntimeError("step_block takes gauges mapped by gauge_map()")
        proj = self._map[1]
        self.mapped_offset()
        base_ref = self._block[1]  # [B, 3, 3]: baseline i, component c
        n_iter = self._map[0]
        out = gauge_resid_t_m  # [B, P, k]: residuals about x_ref, mapped
        n_resid = proj.shape[-1] - 10
        post = out[:, :n_resid]
        closure = torch.sqrt(torch.sum(post * post, dim=1) / proj.shape[0])
        moves = out[:, n_resid : n_resid + 9].unflatten(1, (3, 3))  # [B, i, c, k]
        args = (base_ref, moves, self.setup.s_cat_body, guide_meas_m, roll_meas_rad,
                self.angles, self.gain.guide, self.gain.roll, n_iter)  # fmt: skip
        d_exp, self.angles = _attitude(*args)
        return d_exp, closure
