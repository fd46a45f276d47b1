"""DP steps 1-3 (model §10): structure from the gauges, body-frame baselines, attitude.

Runs every simulated millisecond, batched over observations (batch dimension first).
In: the 38 measured gauge lengths [B, 38] (m); the a-priori guide and science directions in the
body frame of the scheduled attitude, s = R_schedᵀ S [B, ·, 3]; the measured guide delays
[B, 2] (m); the roll measurement [B] (rad).
Out: estimated fiducial positions [B, 12, 3] (m) with the closure diagnostic [B] (m); the
science, guide A and guide B baselines [B, 3, 3] (m, body frame); the attitude angles [B, 3]
(rad) and rotation relative to the scheduled attitude; the expected science delay [B] (m).

Choices (where model §10 leaves room):

- Frame: the six coordinates ``Geometry.frame_fixed`` (K1 x, y, z; K2 y, z; K3 z for
  ``sim_classic``) are held at their design values, which removes the six rigid-body motions
  the gauges cannot see and ties the body frame to the kites; the solver checks at
  construction that the remaining 30 unknowns have full rank.  The estimate is therefore the
  as-built structure moved rigidly so that those six coordinates take their design values.
- Solver: Gauss-Newton with the Jacobian frozen at a linearisation point (the design table by
  default): x ← x + G (ℓ_meas − ℓ(x)) with the gain G = (JᵀJ)⁻¹Jᵀ embedded in the 36
  coordinates (zero rows for the fixed ones), one batched matmul per iteration.  At its fixed
  point the residual is orthogonal to the columns of the design Jacobian instead of the
  current one; as the unit vectors along the gauges move by ~1e-6 for µm offsets, the iteration
  contracts by ~1e-6 per step and the fixed point differs from the exact least-squares solution
  by ~1e-6 of the noise-driven displacement (femtometres).  Start from the design table with
  a few iterations (lead-in), then one iteration per millisecond from the previous solution.
  :meth:`StructureSolver.relinearize` recomputes the gain per observation when asked.
- Closure: RMS over the M gauges of the post-fit residual ℓ_meas − ℓ(x̂), recomputed at the
  new positions (not the linearised residual).  Its expectation for white gauge noise σ is
  σ √((M − 30)/M).
- Attitude: unknowns (roll, pitch, yaw) with R = R_sched R_small, R_small = R_x R_y R_z
  (``fullsim.mission.spacecraft.small_rotation``); measurements
  d_g = (R B_g)·S_g = B_g·(R_smallᵀ s_g)
  for each guide and the roll measurement, whose model is the roll angle itself (the same
  parameterisation as the truth roll estimator).  Weighted least squares, weights 1/σ², solved
  by Gauss-Newton (Jacobian recomputed each iteration: the lead-in, the reference path) or,
  in the 1 kHz loop, with the gain frozen per observation (:meth:`AttitudeSolver.gain`): the
  Jacobian moves by ~θ ~ 1e-5 relative over arcsec rotations, so each iteration contracts the
  error by ~1e-5: starting from the previous millisecond's solution, the loop's one iteration
  per millisecond (:class:`fullsim.dp.Processing`) tracks it to ~1e-14 rad.
  Any number of guides G ≥ 2 is accepted.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from fullsim.mission.spacecraft import (
    SIM_CLASSIC,
    Geometry,
    gauge_lengths,
    incidence_matrix,
    small_rotation,
)

__all__ = [
    "StructureState",
    "StructureSolver",
    "baselines",
    "AttitudeGain",
    "AttitudeSolution",
    "AttitudeSolver",
    "guide_delay_model",
    "solve_attitude",
    "expected_delay",
    "attitude_matrix",
]


class StructureState(NamedTuple):
    """State of the structure solution of a batch.

    Attributes
    ----------
    positions_m : Tensor[B, N, 3]
        Current estimate of the fiducial positions in the kite-fixed body frame, metres.
    gain : Tensor[3N, M] or Tensor[B, 3N, M]
        Gauss-Newton gain (zero rows for the fixed coordinates), shared or per observation.
    lengths_m : Tensor[B, M] or None
        Gauge lengths of ``positions_m`` (kept from the closure computation, so the next step
        does not recompute them).
    """

    positions_m: Tensor
    gain: Tensor
    lengths_m: Tensor | None = None


class StructureSolver:
    """Gauss-Newton estimate of the fiducial positions from the gauge lengths (model §10.1).

    Parameters
    ----------
    geometry : Geometry
        Design table, gauge list and the six frame-fixing coordinates.
    device : torch.device or str, optional
        Where the tensors live (CPU by default).

    Raises
    ------
    ValueError
        If the frame constraints leave the reduced Jacobian rank deficient.
    """

    def __init__(self, geometry: Geometry = SIM_CLASSIC, device: torch.device | str | None = None):
        self.geometry = geometry
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        n = geometry.n_fiducials
        self.incidence = torch.tensor(incidence_matrix(geometry), device=self.device)
        fixed = sorted(3 * f + a for f, a in geometry.frame_fixed)
        if len(set(fixed)) != 6:
            raise ValueError(f"frame_fixed must name six distinct coordinates, got {fixed}")
        self.fixed = torch.as_tensor(fixed, dtype=torch.int64, device=self.device)
        free = [i for i in range(3 * n) if i not in fixed]
        self.free = torch.as_tensor(free, dtype=torch.int64, device=self.device)
        self.design_m = torch.tensor(np.array(geometry.design_m), device=self.device)
        jac = self.jacobian(self.design_m)[:, self.free]
        sv = torch.linalg.svdvals(jac)
        if sv[-1] <= 1e-10 * sv[0]:
            raise ValueError(
                f"frame constraints {geometry.frame_fixed} leave the structure solution rank "
                f"deficient (singular values of the reduced Jacobian down to {sv[-1]:.3g})"
            )
        self.gain = self._gain(self.design_m)

    @property
    def n_unknowns(self) -> int:
        """Number of free coordinates (3N − 6)."""
        return int(self.free.numel())

    def lengths(self, positions_m: Tensor) -> Tensor:
        """Gauge lengths ``[..., M]`` (m) of positions ``[..., N, 3]`` (m)."""
        return gauge_lengths(positions_m, self.geometry)

    def jacobian(self, positions_m: Tensor) -> Tensor:
        """∂ℓ/∂x ``[..., M, 3N]`` at positions ``[..., N, 3]``: ±unit vectors along the gauges."""
        diff = self.incidence @ positions_m
        unit = diff / torch.linalg.vector_norm(diff, dim=-1, keepdim=True)
        jac = self.incidence[:, :, None] * unit[..., :, None, :]
        return jac.flatten(-2)

    def _gain(self, positions_m: Tensor) -> Tensor:
        jac = self.jacobian(positions_m)[..., self.free]
        normal = jac.transpose(-1, -2) @ jac
        reduced = torch.linalg.solve(normal, jac.transpose(-1, -2))
        shape = (*jac.shape[:-2], 3 * self.geometry.n_fiducials, self.geometry.n_gauges)
        gain = torch.zeros(shape, dtype=torch.float64, device=self.device)
        gain[..., self.free, :] = reduced
        return gain

    def init(self, batch: int) -> StructureState:
        """State at the start of an observation: the design table, gain at the design."""
        pos = self.design_m.expand(batch, -1, -1).clone()
        return StructureState(positions_m=pos, gain=self.gain)

    def relinearize(self, state: StructureState) -> StructureState:
        """Recompute the gain per observation at the current estimate (``[B, 3N, M]``)."""
        return state._replace(gain=self._gain(state.positions_m))

    def step(
        self, state: StructureState, gauge_meas_m: Tensor, n_iter: int = 1
    ) -> tuple[StructureState, Tensor, Tensor]:
        """Gauss-Newton iterations from the current state for one millisecond's gauges.

        Parameters
        ----------
        state : StructureState
            Previous solution (or :meth:`init`).
        gauge_meas_m : Tensor[B, M]
            Measured gauge lengths, metres.
        n_iter : int
            Iterations (a few at the first millisecond, 1 afterwards).

        Returns
        -------
        state : StructureState
            Updated state.
        positions_m : Tensor[B, N, 3]
            Estimated fiducial positions, metres.
        closure_rms_m : Tensor[B]
            RMS of the post-fit gauge residuals, metres.
        """
        x = state.positions_m
        gain_t = state.gain.transpose(-1, -2)
        lengths = state.lengths_m
        for _ in range(n_iter):
            resid = gauge_meas_m - (self.lengths(x) if lengths is None else lengths)
            lengths = None
            if gain_t.dim() == 2:
                dx = resid @ gain_t
            else:
                dx = (resid[:, None, :] @ gain_t)[:, 0]
            x = x + dx.view_as(x)
        lengths = self.lengths(x)
        post = gauge_meas_m - lengths
        closure = torch.sqrt(torch.mean(post * post, dim=-1))
        return state._replace(positions_m=x, lengths_m=lengths), x, closure

    def formal_covariance(self, sigma_m: float) -> Tensor:
        """Formal covariance ``[3N, 3N]`` (m²) for white gauge noise σ at the design gain.

        σ² G Gᵀ = σ² (JᵀJ)⁻¹ on the free coordinates, zero on the fixed ones.
        """
        return sigma_m**2 * (self.gain @ self.gain.T)


def baselines(positions_m: Tensor, geometry: Geometry = SIM_CLASSIC) -> Tensor:
    """Body-frame baselines (science, guide A, guide B) from fiducial positions (model §10.2).

    Parameters
    ----------
    positions_m : Tensor[..., N, 3]
        Fiducial positions, metres.
    geometry : Geometry
        Design whose baseline index pairs are used.

    Returns
    -------
    Tensor[..., 3, 3]
        B = x_end − x_start for each interferometer, metres.
    """
    key = (geometry.baselines, str(positions_m.device))
    if key not in _BASELINE_INDEX:
        idx = torch.as_tensor(geometry.baseline_array, device=positions_m.device)
        _BASELINE_INDEX[key] = (idx[:, 0].contiguous(), idx[:, 1].contiguous())
    start, end = _BASELINE_INDEX[key]
    return positions_m[..., end, :] - positions_m[..., start, :]


_BASELINE_INDEX: dict[tuple, tuple[Tensor, Tensor]] = {}


class AttitudeGain(NamedTuple):
    """Linearised weighted least-squares gain of the attitude fit at one linearisation point.

    Attributes
    ----------
    guide : Tensor[B, 3, G]
        (HᵀWH)⁻¹ HᵀW restricted to the guide delays, rad per metre.
    roll : Tensor[B, 3]
        The same for the roll measurement, rad per rad.
    information : Tensor[B, 3, 3]
        HᵀWH (rad⁻²); its inverse is the formal covariance of the angles.
    """

    guide: Tensor
    roll: Tensor
    information: Tensor


class AttitudeSolution(NamedTuple):
    """Attitude of a batch relative to the scheduled attitude.

    Attributes
    ----------
    angles_rad : Tensor[B, 3]
        (roll, pitch, yaw) about body x̂, ŷ, ẑ, radians.
    rotation : Tensor[B, 3, 3]
        R_small(angles); the estimated attitude is R_sched @ rotation.
    """

    angles_rad: Tensor
    rotation: Tensor


def _guide_delays(R: Tensor, s_body: Tensor, baseline_m: Tensor) -> Tensor:
    # d = B·(Rᵀ s); the row form s R gives Rᵀ s for every guide in one bmm.
    return ((s_body @ R) * baseline_m).sum(-1)


def guide_delay_model(
    angles_rad: Tensor, s_body: Tensor, baseline_m: Tensor
) -> tuple[Tensor, Tensor]:
    """Modelled guide delays and their partials with respect to the attitude angles.

    Parameters
    ----------
    angles_rad : Tensor[B, 3]
        (roll, pitch, yaw) relative to the scheduled attitude, radians.
    s_body : Tensor[B, G, 3]
        Guide directions in the scheduled body frame, s = R_schedᵀ S.
    baseline_m : Tensor[B, G, 3]
        Guide baselines in the body frame, metres.

    Returns
    -------
    delay_m : Tensor[B, G]
        d = (R_small B)·s, metres.
    jacobian : Tensor[B, G, 3]
        ∂d/∂(roll, pitch, yaw), metres per radian.

    Notes
    -----
    With R = R_x R_y R_z: ∂R/∂a = [x̂]× R, ∂R/∂b = [R_x ŷ]× R, ∂R/∂c = R [ẑ]×, and
    s·(n × q) = n·(q × s), so with q = R B and p = Rᵀ s the partials are x̂·(q × s),
    (0, cos a, sin a)·(q × s) and ẑ·(B × p).
    """
    R = small_rotation(angles_rad)
    q = baseline_m @ R.transpose(-1, -2)
    p = s_body @ R
    delay = (p * baseline_m).sum(-1)
    qs = torch.linalg.cross(q, s_body, dim=-1)
    bp = torch.linalg.cross(baseline_m, p, dim=-1)
    ca = torch.cos(angles_rad[:, 0:1])
    sa = torch.sin(angles_rad[:, 0:1])
    jac = torch.stack([qs[..., 0], ca * qs[..., 1] + sa * qs[..., 2], bp[..., 2]], dim=-1)
    return delay, jac


class AttitudeSolver:
    """Weighted least-squares attitude from the guide delays and the roll measurement.

    Parameters
    ----------
    sigma_guide_m : float or sequence of float (length G)
        Guide delay errors for the weights, metres (> 0).
    sigma_roll_rad : float
        Roll measurement error, radians (> 0).
    device : torch.device or str, optional
        Where the weights live.

    Notes
    -----
    Measurements z = (d_1..d_G, roll), model h(θ) = ((R_small(θ) B_g)·s_g, θ_roll), weights
    W = diag(1/σ²).  :meth:`solve` without a gain is Gauss-Newton, the Jacobian recomputed at
    every iterate; with a gain from :meth:`gain` (computed once per observation, e.g. at the
    start of the lead-in) the Jacobian is frozen and each iteration costs only the nonlinear
    model and one small matmul.  For G = 2 the system is square and both converge to the same
    exact solution; with more guides the frozen-Jacobian fixed point differs from the exact
    optimum by the relative change of the Jacobian (~θ ~ 1e-5) times the noise-driven offset.
    """

    def __init__(
        self,
        sigma_guide_m: float | list[float] | tuple[float, ...],
        sigma_roll_rad: float,
        device: torch.device | str | None = None,
    ):
        sig = np.atleast_1d(np.asarray(sigma_guide_m, dtype=np.float64))
        if np.any(sig <= 0):
            raise ValueError(f"sigma_guide_m = {sigma_guide_m}: must be > 0 (it sets the weights)")
        if sigma_roll_rad <= 0:
            raise ValueError(f"sigma_roll_rad = {sigma_roll_rad}: must be > 0 (it sets the weight)")
        self.w_guide = torch.tensor(sig**-2, device=device)
        self.w_roll = float(sigma_roll_rad) ** -2
        self.device = device

    def gain(
        self, s_guide_body: Tensor, baseline_guide_m: Tensor, angles_rad: Tensor | None = None
    ) -> AttitudeGain:
        """Gain (HᵀWH)⁻¹HᵀW at the given angles (zero if omitted).

        Parameters
        ----------
        s_guide_body : Tensor[B, G, 3]
            Guide directions in the scheduled body frame.
        baseline_guide_m : Tensor[B, G, 3]
            Guide baselines (body frame), metres.
        angles_rad : Tensor[B, 3], optional
            Linearisation point.

        Returns
        -------
        AttitudeGain
        """
        if angles_rad is None:
            angles_rad = s_guide_body.new_zeros(s_guide_body.shape[0], 3)
        _, jac = guide_delay_model(angles_rad, s_guide_body, baseline_guide_m)
        w_guide = self.w_guide.to(jac.device)
        wjac_t = (jac * w_guide[:, None]).transpose(-1, -2)  # HᵀW, [B, 3, G]
        info = wjac_t @ jac
        info[:, 0, 0] += self.w_roll
        rhs = torch.cat([wjac_t, torch.zeros_like(wjac_t[..., :1])], dim=-1)
        rhs[:, 0, -1] = self.w_roll
        k = torch.linalg.solve(info, rhs)
        return AttitudeGain(guide=k[..., :-1], roll=k[..., -1], information=info)

    def solve(
        self,
        s_guide_body: Tensor,
        baseline_guide_m: Tensor,
        delay_guide_m: Tensor,
        roll_meas_rad: Tensor,
        angles0_rad: Tensor | None = None,
        n_iter: int = 2,
        gain: AttitudeGain | None = None,
    ) -> AttitudeSolution:
        """Iterate the attitude fit for one millisecond.

        Parameters
        ----------
        s_guide_body : Tensor[B, G, 3]
            A-priori guide directions of date in the scheduled body frame, R_schedᵀ S_guide.
        baseline_guide_m : Tensor[B, G, 3]
            Estimated guide baselines (body frame), metres.
        delay_guide_m : Tensor[B, G]
            Measured guide delays, metres.
        roll_meas_rad : Tensor[B]
            Roll measurement, radians.
        angles0_rad : Tensor[B, 3], optional
            Starting angles (the previous millisecond's solution); zero if omitted.
        n_iter : int
            Iterations.
        gain : AttitudeGain, optional
            Frozen gain (see the class notes); Gauss-Newton with a fresh Jacobian if omitted.

        Returns
        -------
        AttitudeSolution
        """
        if angles0_rad is None:
            angles = s_guide_body.new_zeros(s_guide_body.shape[0], 3)
        else:
            angles = angles0_rad
        for _ in range(n_iter):
            k = gain if gain is not None else self.gain(s_guide_body, baseline_guide_m, angles)
            R = small_rotation(angles)
            resid = delay_guide_m - _guide_delays(R, s_guide_body, baseline_guide_m)
            step = (k.guide @ resid[..., None])[..., 0]
            angles = angles + (step + k.roll * (roll_meas_rad - angles[:, 0])[:, None])
        return AttitudeSolution(angles, small_rotation(angles))


def solve_attitude(
    s_guide_body: Tensor,
    baseline_guide_m: Tensor,
    delay_guide_m: Tensor,
    roll_meas_rad: Tensor,
    sigma_guide_m: float | list[float] | tuple[float, ...],
    sigma_roll_rad: float,
    angles0_rad: Tensor | None = None,
    n_iter: int = 2,
) -> AttitudeSolution:
    """Gauss-Newton attitude fit in one call (see :class:`AttitudeSolver` for the arguments)."""
    solver = AttitudeSolver(sigma_guide_m, sigma_roll_rad, device=delay_guide_m.device)
    return solver.solve(
        s_guide_body, baseline_guide_m, delay_guide_m, roll_meas_rad, angles0_rad, n_iter
    )


def expected_delay(rotation: Tensor, baseline_m: Tensor, s_body: Tensor) -> Tensor:
    """Expected delay (R B)·S = B·(R_smallᵀ s) for a star (model §10.4).

    Parameters
    ----------
    rotation : Tensor[B, 3, 3]
        R_small from :func:`solve_attitude`.
    baseline_m : Tensor[B, 3]
        Body-frame baseline (science), metres.
    s_body : Tensor[B, 3]
        Catalog direction of date in the scheduled body frame, R_schedᵀ S_catalog.

    Returns
    -------
    Tensor[B]
        Delay, metres.
    """
    return ((rotation @ baseline_m[..., None])[..., 0] * s_body).sum(-1)


def attitude_matrix(R_sched: Tensor, angles_rad: Tensor) -> Tensor:
    """Estimated attitude R_sched R_small(angles) ``[..., 3, 3]`` (body to inertial)."""
    return R_sched @ small_rotation(angles_rad)
