"""Step 1, GEN (model §4-5): truth of a vibrating, rocking spacecraft at every PZT sub-step.

In: the static truth of a batch of observations (:class:`GenStatic`: scheduled attitude, true
star directions in the scheduled body frame, as-built structure, vibration frequencies and
phases, rocking amplitude) and a millisecond index.  Out (:class:`GenOut`): the true geometric
delays of the three interferometers and of the catalog direction at the sub-step midpoints,
the millisecond means of the 38 gauge lengths and of the roll angle.

Truth directions are held fixed over an observation at their value of date at mid-time: over
30 s a star moves by at most ~10⁻⁵ µas through proper motion and parallax, far below
anything the simulator resolves (docs/model.md).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from fullsim.compiled import fused, fused_enabled
from fullsim.mission.spacecraft import (
    SIM_CLASSIC,
    Geometry,
    gauge_lengths,
    incidence_matrix,
    rocking_components,
)

__all__ = [
    "GenStatic",
    "GenOut",
    "gen_step",
    "BlockGen",
    "StepGen",
    "vibration_mean_factor",
    "vibration_interval_factor",
    "rotate_rows_small",
    "rotated_dots",
    "gauge_linearisation",
]


class GenStatic(NamedTuple):
    """Per-batch truth that does not change within an observation.

    Attributes
    ----------
    t0_tile_s : Tensor[B]
        Start of the simulated span (lead-in) relative to the tile start, seconds.
    s_body : Tensor[B, 4, 3]
        Unit directions in the scheduled body frame, R_schedᵀ S, of the science star, guide A,
        guide B (true) and the science star's catalog direction (for the truth of d_reg).
    positions_m : Tensor[N, 3]
        As-built fiducial positions (body frame), metres.
    vib_freq_hz : Tensor[N, 3]
        Vibration frequency of every fiducial coordinate, Hz.
    vib_phase_rad : Tensor[B, N, 3]
        Vibration phases of each observation's tile, radians.
    vib_amplitude_m : float
        Vibration amplitude, metres.
    rock_amplitude_rad : float
        Rocking peak angle, radians.
    rock_slot_s : float
        Rocking slot length, seconds.
    n_sub : int
        Sub-steps per step.
    step_s : float
        Step length, seconds (1 ms in the full simulator, τ in the surrogate).
    vib_sub_factor : Tensor[N, 3]
        Factor on the vibration at each sub-step midpoint: 1 for instantaneous values (full
        simulator), the mean of the sinusoid over a sub-step for the surrogate, whose one
        sub-step stands for the whole τ step.
    vib_mean_factor : Tensor[N, 3]
        Factor giving the step mean of the vibration seen by the gauges from its value at the
        step centre.
    gauge0_m : Tensor[M]
        Gauge lengths of the still (as-built) structure, metres.
    gauge_jac_t : Tensor[3N, M]
        ∂(gauge length)/∂(fiducial coordinate) at the still structure (unit vectors along the
        gauges), transposed for a row-vector matmul.
    """

    t0_tile_s: Tensor
    s_body: Tensor
    positions_m: Tensor
    vib_freq_hz: Tensor
    vib_phase_rad: Tensor
    vib_amplitude_m: float
    rock_amplitude_rad: float
    rock_slot_s: float
    n_sub: int
    step_s: float
    vib_sub_factor: Tensor
    vib_mean_factor: Tensor
    gauge0_m: Tensor
    gauge_jac_t: Tensor


class GenOut(NamedTuple):
    """Truth of one millisecond.

    Attributes
    ----------
    delay_m : Tensor[B, n_sub, 4]
        True geometric delays (R_true B_true)·S at each sub-step midpoint for the science,
        guide A, guide B interferometers and (science baseline) the catalog direction, metres.
    gauge_m : Tensor[B, 38] or None
        Gauge lengths of the step-mean positions, metres (None from
        :class:`BlockGen` with ``gauges=False``).
    roll_rad : Tensor[B]
        True roll relative to the scheduled attitude, mean over the sub-steps, radians.
    """

    delay_m: Tensor
    gauge_m: Tensor | None
    roll_rad: Tensor


def vibration_mean_factor(freq_hz: Tensor, n_sub: int, step_s: float) -> Tensor:
    """Mean of a unit sinusoid over the ``n_sub`` sub-step midpoints of a step of ``step_s``,
    relative to its value at the step centre: sin(S ω h/2) / (S sin(ω h/2)), h = step/S."""
    half = math.pi * freq_hz * (step_s / n_sub)
    return torch.sin(n_sub * half) / (n_sub * torch.sin(half))


def vibration_interval_factor(freq_hz: Tensor, length_s: float) -> Tensor:
    """Mean of a unit sinusoid over an interval of ``length_s`` relative to its centre value,
    sin(ω L/2) / (ω L/2) (the surrogate's step average)."""
    x = math.pi * freq_hz * length_s
    return torch.sin(x) / x


def gauge_linearisation(positions_m: Tensor, geometry: Geometry) -> tuple[Tensor, Tensor]:
    """Lengths ``[M]`` and transposed Jacobian ``[3N, M]`` of the gauges at ``positions_m``."""
    lengths = gauge_lengths(positions_m, geometry)
    inc = torch.as_tensor(incidence_matrix(geometry), dtype=positions_m.dtype,
                          device=positions_m.device)  # fmt: skip
    diff = inc @ positions_m  # [M, 3], second minus first fiducial
    unit = diff / lengths[:, None]
    jac = inc[:, :, None] * unit[:, None, :]  # [M, N, 3]
    return lengths, jac.reshape(len(lengths), -1).T.contiguous()


def rotate_rows_small(v: Tensor, theta: Tensor) -> Tensor:
    """Rᵀ v for the rotation R of rotation vector ``theta``, exact for |θ| ≲ 10⁻⁴ rad.

    Parameters
    ----------
    v : Tensor[..., 3]
        Vectors (broadcast against ``theta``).
    theta : Tensor[..., 3]
        Rotation vectors, radians.

    Notes
    -----
    Rodrigues' formula for the rotation by −θ: v cos θ − (θ × v) sin θ/θ + θ (θ·v)(1 − cos θ)/θ²,
    with the series cos θ = 1 − θ²/2, sin θ/θ = 1 − θ²/6, (1 − cos θ)/θ² = 1/2 − θ²/24; the
    dropped θ⁴ terms are below 10⁻²⁰ for the arcsecond rocking (far below float64 rounding).
    A single-axis rotation, as in the rocking, is the rotation of its rotation vector.
    """
    tx, ty, tz = theta[..., 0:1], theta[..., 1:2], theta[..., 2:3]
    vx, vy, vz = v[..., 0:1], v[..., 1:2], v[..., 2:3]
    t2 = tx * tx + ty * ty + tz * tz
    dot = tx * vx + ty * vy + tz * vz
    cross = torch.cat([ty * vz - tz * vy, tz * vx - tx * vz, tx * vy - ty * vx], dim=-1)
    return v * (1.0 - 0.5 * t2) - cross * (1.0 - t2 / 6.0) + theta * (dot * (0.5 - t2 / 24.0))


def gen_step(static: GenStatic, step: int, geometry: Geometry = SIM_CLASSIC) -> GenOut:
    """Truth at the sub-step midpoints of step ``step`` of the simulated span.

    Notes
    -----
    R_true = R_sched R_rock, so a direction in the true body frame is R_rockᵀ (R_schedᵀ S); in
    row-vector form ``s @ R_rock``.  Positions are the as-built table plus the corner-cube
    vibration; baselines B = x_end − x_start of the true positions at every sub-step.  The
    gauges see the step mean of the positions: the mean of a sinusoid is its value at the
    centre times :attr:`GenStatic.vib_mean_factor`.  Their lengths are the still lengths plus
    the projection of the mean displacement on the gauge directions: the neglected terms are
    second order in the nm vibration, |δ⊥|²/2L ~ 10⁻¹⁸ m (as is the difference between the
    mean of the lengths and the length of the mean positions).
    """
    return StepGen(static, geometry)(step)


class _Phases(NamedTuple):
    """What GEN's addition-theorem vibration needs per batch (see :class:`StepGen`)."""

    base0: Tensor  # [3, 3] still baselines
    w: Tensor  # [N, 3] angular frequencies, rad/s
    ends: Tensor  # [6] baseline end fiducials, [start, end] per interferometer
    gauge_s: Tensor  # [B, 3N] A·mean factor·sin θ
    gauge_c: Tensor  # [B, 3N] A·mean factor·cos θ
    end_s: Tensor  # [B, 6, 3] A·sub factor·sin θ at the baseline ends
    end_c: Tensor  # [B, 6, 3]


def _phases(static: GenStatic, geometry: Geometry) -> _Phases:
    """θ = ω t₀ + φ of every vibrating coordinate, as amplitude-weighted sin θ and cos θ."""
    dev = static.t0_tile_s.device
    b_idx = torch.as_tensor(geometry.baseline_array, device=dev)
    pos0 = static.positions_m
    w = (2.0 * math.pi) * static.vib_freq_hz
    theta = static.t0_tile_s[:, None, None] * w + static.vib_phase_rad  # [B, N, 3]
    amp = static.vib_amplitude_m * static.vib_mean_factor
    ends = b_idx.reshape(-1)
    amp_sub = static.vib_amplitude_m * static.vib_sub_factor[ends]  # [6, 3]
    return _Phases(
        base0=pos0[b_idx[:, 1]] - pos0[b_idx[:, 0]],
        w=w,
        ends=ends,
        gauge_s=(amp * torch.sin(theta)).flatten(-2),
        gauge_c=(amp * torch.cos(theta)).flatten(-2),
        end_s=amp_sub * torch.sin(theta[:, ends]),
        end_c=amp_sub * torch.cos(theta[:, ends]),
    )


class StepGen:
    """GEN for the full simulator: :func:`gen_step` with the batch's vibration phases kept.

    Parameters
    ----------
    static : GenStatic
    geometry : Geometry

    Notes
    -----
    The vibration sin(ω t + φ) at t = t₀ + s, with the offset s from the span start shared by
    the batch, is evaluated by the addition theorem as sin θ cos ψ + cos θ sin ψ with θ = ω t₀ + φ
    per observation (here, once) and ψ = ω s per step (a few dozen values, shared): no
    transcendental call per observation and step (the arguments reach 10⁵ rad, where a
    vectorised sine falls back to its slow range reduction).  The two forms differ by the
    rounding of the arguments, ~10⁻¹¹ rad at 10⁵ rad, i.e. ~10⁻²⁰ m on the nanometre vibration.
    The truth delays are :func:`rotated_dots` of the rocking rotation vectors.
    """

    def __init__(self, static: GenStatic, geometry: Geometry = SIM_CLASSIC):
        self.static = static
        dev = static.t0_tile_s.device
        self.ph = _phases(static, geometry)
        self.vibrating = static.vib_amplitude_m > 0.0
        self.star_baseline = torch.tensor([0, 1, 2, 0], device=dev)
        self.frac = (
            torch.arange(static.n_sub, dtype=torch.float64, device=dev) + 0.5
        ) / static.n_sub
        self.w_ends, self.w_flat = self.ph.w[self.ph.ends], self.ph.w.flatten()
        # Component by component with the sub-steps last, as in BlockGen (torch vectorises its
        # loops along the last axis): end-point amplitudes [B, 6, 3, 1], directions [B, 4, 1].
        self.end_s, self.end_c = self.ph.end_s[..., None], self.ph.end_c[..., None]
        self.v = _direction_components(static)

    def __call__(self, step: int) -> GenOut:
        """Truth at the sub-step midpoints of step ``step`` (as :func:`gen_step`)."""
        st, ph = self.static, self.ph
        offs = (step + self.frac) * st.step_s  # [S], s from the span start
        t = st.t0_tile_s[:, None] + offs  # [B, S]
        ang = rocking_components(t, st.rock_amplitude_rad, st.rock_slot_s)  # 3 × [B, S]
        B = t.shape[0]
        if self.vibrating:
            psi = (offs[:, None, None] * self.w_ends).permute(1, 2, 0)  # [6, 3, S]
            # The end points [B, 6, 3, S], the baselines and the rotated dots: elementwise only,
            # so fused kernels give the same bits (fullsim.compiled).
            truth = _vibrating_truth_fused if fused_enabled(t) else _vibrating_truth
            delay = truth(self.end_s, self.end_c, torch.cos(psi), torch.sin(psi), ph.base0,
                          *self.v, *ang, self.star_baseline)  # fmt: skip
            psi_c = ((step + 0.5) * st.step_s) * self.w_flat  # [3N], at the step centre
            disp = ph.gauge_s * torch.cos(psi_c) + ph.gauge_c * torch.sin(psi_c)  # [B, 3N]
            gauges = torch.addmm(st.gauge0_m, disp, st.gauge_jac_t)
        else:
            base = ph.base0[..., None].expand(B, -1, -1, st.n_sub)
            gauges = st.gauge0_m.expand(B, -1)
            delay = _truth_delays(self.v, ang, base, self.star_baseline)
        # The roll's mean over the sub-steps from the [B, S, 3] layout it always had: torch's
        # mean sums a strided and a contiguous row in different orders for some S (1 ulp).
        roll = torch.stack(ang, dim=-1)[..., 0].mean(dim=1)
        return GenOut(delay, gauges, roll)


class BlockGen:
    """GEN for the surrogate: the truth of any run of steps at once, one sub-step per step.

    The same quantities as :func:`gen_step` with a time axis (``delay_m [B, k, 4]``,
    ``gauge_m [B, k, 38]``, ``roll_rad [B, k]``; with one sub-step the step centre is the only
    sample, so the sub-step and the step-mean vibration are taken at the same time).

    Parameters
    ----------
    static : GenStatic
        The batch's static truth (``n_sub`` must be 1).
    n_steps : int
        Steps of the simulated span.
    geometry : Geometry

    Notes
    -----
    The vibration sin(ω t + φ) at t = t₀ + (j + ½) τ is evaluated by the addition theorem as
    sin θ cos ψⱼ + cos θ sin ψⱼ with θ = ω t₀ + φ per observation and ψⱼ = ω (j + ½) τ shared by
    the batch, both tabulated here once: no transcendental call per step and observation (the
    arguments reach 10⁵ rad, where a vectorised sine falls back to its slow range reduction).
    The two forms differ by the rounding of the arguments, ~10⁻¹¹ rad at 10⁵ rad, i.e.
    ~10⁻²⁰ m on the nanometre vibration.
    """

    def __init__(self, static: GenStatic, n_steps: int, geometry: Geometry = SIM_CLASSIC):
        if static.n_sub != 1:
            raise ValueError(f"BlockGen needs one sub-step per step, got n_sub = {static.n_sub}")
        self.static = static
        dev = static.t0_tile_s.device
        ph = _phases(static, geometry)
        self.base0 = ph.base0
        self.vibrating = static.vib_amplitude_m > 0.0
        self.star_baseline = torch.tensor([0, 1, 2, 0], device=dev)
        self.v = _direction_components(static)
        if not self.vibrating:
            return
        steps = torch.arange(n_steps, dtype=torch.float64, device=dev) + 0.5
        psi = (steps * static.step_s)[:, None, None] * ph.w  # [n, N, 3]
        self.cos_psi, self.sin_psi = torch.cos(psi).flatten(-2), torch.sin(psi).flatten(-2)
        self.gauge_s, self.gauge_c = ph.gauge_s, ph.gauge_c  # [B, 3N]
        # [cos ψ | sin ψ] with the steps last, the right operand of the mapped products.
        self.psi_t = torch.cat([self.cos_psi, self.sin_psi], dim=-1).T.contiguous()  # [2·3N, n]
        self._mapped = None
        # Sub-step vibration of the baseline end points only: [start, end] per interferometer,
        # with the steps last ([6, 3, n]): the truth is evaluated component by component on
        # [B, ..., k] tensors, whose elementwise products torch vectorises along the steps
        # (a last axis of 3 or 4 runs its loops 5-8x slower).
        self.end_s, self.end_c = ph.end_s[..., None], ph.end_c[..., None]  # [B, 6, 3, 1]
        self.end_cos_psi = torch.cos(psi[:, ph.ends]).permute(1, 2, 0).contiguous()  # [6, 3, n]
        self.end_sin_psi = torch.sin(psi[:, ph.ends]).permute(1, 2, 0).contiguous()

    def mapped_operands(self, gauge_map: Tensor) -> tuple[Tensor, Tensor] | None:
        """The mapped vibration of the gauge lengths as one product, steps last.

        (ℓ − ℓ_still) @ gauge_map at the steps j0 … j0 + k − 1 is ``table_t @ psi_t[:, j0 :
        j0 + k]``: ℓ − ℓ_still = [A sin θ | A cos θ] ⊙ [cos ψⱼ | sin ψⱼ] @ J (J the gauges'
        Jacobian at the still structure), so table_t = ([A sin θ ⊙ J; A cos θ ⊙ J] @
        gauge_map)ᵀ per observation, built once per map.

        Parameters
        ----------
        gauge_map : Tensor[M, P]
            DP's linear map of the gauges (:meth:`fullsim.dp.Processing.gauge_map`).

        Returns
        -------
        (table_t, psi_t) : (Tensor[B, P, 2·3N], Tensor[2·3N, n_steps]), or None
            None for a still structure (its mapped vibration is zero).
        """
        if not self.vibrating:
            return None
        if self._mapped is None or self._mapped[0] is not gauge_map:
            jm = self.static.gauge_jac_t @ gauge_map  # [3N, P]
            table = torch.cat(
                [self.gauge_s[:, :, None] * jm, self.gauge_c[:, :, None] * jm], dim=1
            )  # [B, 2·3N, P]
            self._mapped = (gauge_map, table.transpose(1, 2).contiguous())
        return self._mapped[1], self.psi_t

    def gauges(self, j0: int, k: int) -> Tensor:
        """Gauge lengths ``[B, k, M]`` of the steps ``j0 … j0 + k − 1`` (still or vibrating),
        without the truth delays (the surrogate's first step takes its gauges explicitly)."""
        if not self.vibrating:
            return self.static.gauge0_m.expand(self.static.t0_tile_s.shape[0], k, -1)
        return self._gauges(j0, k)

    def _gauges(self, j0: int, k: int) -> Tensor:
        """Gauge lengths ``[B, k, M]`` of the vibrating structure."""
        B = self.gauge_s.shape[0]
        cp, sp = self.cos_psi[j0 : j0 + k], self.sin_psi[j0 : j0 + k]  # [k, 3N]
        disp = self.gauge_s[:, None] * cp + self.gauge_c[:, None] * sp  # [B, k, 3N]
        gauges = torch.addmm(self.static.gauge0_m, disp.flatten(0, 1), self.static.gauge_jac_t)
        return gauges.view(B, k, -1)

    def __call__(self, j0: int, k: int, gauges: bool = True) -> GenOut:
        """Truth of the steps ``j0 … j0 + k − 1``.

        With ``gauges=False`` the gauge lengths are not evaluated (``gauge_m`` is None): the
        surrogate takes them mapped by DP's linear map, as the product of
        :meth:`mapped_operands`.
        """
        st = self.static
        dev = st.t0_tile_s.device
        steps = torch.arange(j0, j0 + k, dtype=torch.float64, device=dev)
        t = st.t0_tile_s[:, None] + (steps + 0.5) * st.step_s  # [B, k]
        # Component by component with the steps last: angles 3 × [B, k], baselines [B, 3, 3, k].
        ang = rocking_components(t, st.rock_amplitude_rad, st.rock_slot_s)  # 3 × [B, k]
        lengths = self.gauges(j0, k) if gauges else None
        if not self.vibrating:
            base = self.base0[..., None].expand(t.shape[0], -1, -1, k)
            return GenOut(_truth_delays(self.v, ang, base, self.star_baseline), lengths, ang[0])
        args = (self.end_s, self.end_c, self.end_cos_psi[..., j0 : j0 + k],
                self.end_sin_psi[..., j0 : j0 + k], self.base0, *self.v, *ang,
                self.star_baseline)  # fmt: skip
        # Elementwise only, so fused kernels give the same bits (fullsim.compiled).
        truth = _vibrating_truth_fused if fused_enabled(t) else _vibrating_truth
        return GenOut(truth(*args), lengths, ang[0])


def _vibrating_truth(end_s, end_c, end_cos, end_sin, base0, vx, vy, vz, ax, ay, az, star_baseline):
    """True delays ``[B, k, 4]`` of :class:`BlockGen` (and of :class:`StepGen`, its k sub-steps
    in place of steps) with a vibrating structure: the
    baselines' end points ``end_s ⊙ cos ψ + end_c ⊙ sin ψ`` (``[B, 6, 3, 1]`` by ``[6, 3, k]``),
    the baselines ``base0 [B, 3, 3]`` plus their ends' difference, and :func:`_truth_delays`
    of the directions ``v*`` (``[B, 4, 1]``) and rocking angles ``a*`` (``[B, k]``)."""
    vib = end_s * end_cos + end_c * end_sin  # [B, 6, 3, k]
    base = base0[..., None] + (vib[:, 1::2] - vib[:, 0::2])  # [B, 3, 3, k]
    return _truth_delays((vx, vy, vz), (ax, ay, az), base, star_baseline)


_vibrating_truth_fused = fused(_vibrating_truth)


def _direction_components(static: GenStatic) -> tuple[Tensor, Tensor, Tensor]:
    """x, y, z of the four directions ``s_body``, each ``[B, 4, 1]`` (for the steps last)."""
    v = static.s_body[..., None]
    return v[:, :, 0], v[:, :, 1], v[:, :, 2]


def _truth_delays(v: tuple, ang: tuple, base: Tensor, star_baseline: Tensor) -> Tensor:
    """True delays ``[B, k, 4]`` from the directions' components ``v`` (3 × ``[B, 4, 1]``), the
    rocking angles ``ang`` (3 × ``[B, k]``) and the baselines ``base [B, 3, 3, k]`` (baseline,
    component, step); the 4th "star" (the catalog direction) uses the science baseline 0."""
    base4 = base.index_select(1, star_baseline)  # [B, 4, 3, k]
    theta = tuple(a[:, None] for a in ang)  # 3 × [B, 1, k]
    dots = rotated_dots(v, theta, (base4[:, :, 0], base4[:, :, 1], base4[:, :, 2]))  # [B, 4, k]
    return dots.transpose(1, 2).contiguous()


def rotated_dots(v: tuple, theta: tuple, b: tuple) -> Tensor:
    """(Rᵀ v)·b of :func:`rotate_rows_small` for every step, written out by components.

    Parameters
    ----------
    v, theta, b : tuple of three Tensors
        The x, y, z components of the directions, of the rotation vectors (radians,
        |θ| ≲ 10⁻⁴) and of the baselines (metres), each broadcastable to the output's shape:
        ``[B, G, 1]``, ``[B, 1, k]`` and ``[B, G, k]`` in GEN (the steps last: torch vectorises
        its elementwise loops along the last axis only, and a last axis of 3 or 4 runs them
        5-8x slower).

    Returns
    -------
    Tensor
        v·b (1 − θ²/2) − θ·(v × b) (1 − θ²/6) + (θ·b)(θ·v)(1/2 − θ²/24), metres: the series of
        :func:`rotate_rows_small` dotted with b ((θ × v)·b = θ·(v × b)), on component tensors
        instead of ``[..., 3]`` vectors (torch's reductions over a last axis of 3 cost ten times
        their arithmetic); the same value to rounding, and the same bits in any layout (the same
        operations per element).
    """
    vx, vy, vz = v
    tx, ty, tz = theta
    bx, by, bz = b
    t2 = tx * tx + ty * ty + tz * tz
    vb = vx * bx + vy * by + vz * bz
    triple = tx * (vy * bz - vz * by) + ty * (vz * bx - vx * bz) + tz * (vx * by - vy * bx)
    tb = tx * bx + ty * by + tz * bz
    tv = tx * vx + ty * vy + tz * vz
    return vb * (1.0 - 0.5 * t2) - triple * (1.0 - t2 / 6.0) + tb * (tv * (0.5 - t2 / 24.0))
