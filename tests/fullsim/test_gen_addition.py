"""GEN's addition-theorem vibration and component delays against a direct evaluation (model §4-5).

:class:`fullsim.gen.StepGen` (the full simulator) and :class:`fullsim.gen.BlockGen` (the
surrogate) evaluate sin(ω t + φ) as sin θ cos ψ + cos θ sin ψ and the truth delays as dot
products written out by components.  The reference here evaluates the model's formulas
directly: the sine of the full argument at every sample time, the exact rotation matrix of the
rocking angles (:func:`fullsim.mission.spacecraft.small_rotation`, a different formula from the
series), the baselines from the vibrated end points and the gauges from the vibrated
positions.  The two differ by the rounding of arguments of up to ~10⁵ rad (~10⁻¹¹ rad, i.e.
~10⁻²⁰ m on the 1 nm vibration) and of the ~10 m delays and gauge lengths (~10⁻¹⁵ m), so they
must agree to 1e-14 m in the delays and 4e-15 m (two roundings of a ~10 m length) in the
gauges; a wrong phase, frequency, sub-step time or factor moves them by up to the vibration
amplitude (1e-9 m) or the rocking (1e-5 m).  The mapped gauges of the surrogate are compared
with the explicit ones times the map on the nanometre vibration itself (1e-17 m).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fullsim.batch import prepare_batch
from fullsim.gen import BlockGen, StepGen
from fullsim.mission.spacecraft import rocking_angles, small_rotation


def _rows(sched, n):
    rt = sched.obs_true.iloc[:n].reset_index(drop=True)
    ra = sched.obs_apriori.iloc[:n].reset_index(drop=True)
    return rt, ra


def _direct(static, geometry, t_s, t_centre_s):
    """Delays [B, S, 4] at times t_s [B, S] and gauges [B, M] at the centres [B], directly."""
    w = 2.0 * math.pi * static.vib_freq_hz  # [N, 3]
    b_idx = torch.as_tensor(geometry.baseline_array)
    amp_sub = static.vib_amplitude_m * static.vib_sub_factor  # [N, 3]
    pos = static.positions_m + amp_sub * torch.sin(
        t_s[..., None, None] * w + static.vib_phase_rad[:, None]
    )
    base = pos[:, :, b_idx[:, 1]] - pos[:, :, b_idx[:, 0]]  # [B, S, 3, 3]
    base4 = torch.cat([base, base[:, :, :1]], dim=2)
    rot = small_rotation(rocking_angles(t_s, static.rock_amplitude_rad, static.rock_slot_s))
    s_true = static.s_body[:, None] @ rot  # row vectors: Rᵀ s
    delays = (s_true * base4).sum(-1)
    amp = static.vib_amplitude_m * static.vib_mean_factor
    disp = amp * torch.sin(t_centre_s[:, None, None] * w + static.vib_phase_rad)  # [B, N, 3]
    gauges = static.gauge0_m + disp.reshape(disp.shape[0], -1) @ static.gauge_jac_t
    return delays, gauges


@pytest.fixture(scope="module")
def statics(config_test_scale, schedule_test_scale):
    rt, ra = _rows(schedule_test_scale, 6)
    full = prepare_batch(config_test_scale, 7, rt, ra)
    fast = prepare_batch(config_test_scale, 7, rt, ra, step_ms=10.0, n_sub=1, noise_prefix="fast")
    return full, fast


@pytest.mark.parametrize("step", [0, 1, 777, 29_999])
def test_step_gen_equals_the_direct_formulas(statics, step):
    su = statics[0]
    st = su.static
    assert st.vib_amplitude_m > 0 and st.rock_amplitude_rad > 0
    frac = (torch.arange(st.n_sub, dtype=torch.float64) + 0.5) / st.n_sub
    t = st.t0_tile_s[:, None] + (step + frac) * st.step_s
    ref_delay, ref_gauge = _direct(st, su.geometry, t, st.t0_tile_s + (step + 0.5) * st.step_s)
    g = StepGen(st, su.geometry)(step)
    np.testing.assert_allclose(g.delay_m, ref_delay, rtol=0, atol=1e-14)
    np.testing.assert_allclose(g.gauge_m, ref_gauge, rtol=0, atol=4e-15)
    # The tested parts are not trivially small: the vibration and rocking move them.
    assert float((ref_gauge - st.gauge0_m).abs().max()) > 1e-10


def test_block_gen_equals_the_direct_formulas(statics):
    su = statics[1]
    st = su.static
    j0, k = 40, 60
    gen = BlockGen(st, 200, su.geometry)
    g = gen(j0, k)
    t = st.t0_tile_s[:, None] + (torch.arange(j0, j0 + k, dtype=torch.float64) + 0.5) * st.step_s
    for i in (0, 17, k - 1):
        ref_delay, ref_gauge = _direct(st, su.geometry, t[:, i : i + 1], t[:, i])
        np.testing.assert_allclose(g.delay_m[:, i : i + 1], ref_delay, rtol=0, atol=1e-14)
        np.testing.assert_allclose(g.gauge_m[:, i], ref_gauge, rtol=0, atol=4e-15)
    # The mapped form (table_t @ psi_t, steps last): the vibration of the lengths, (ℓ − ℓ_still),
    # times the map, evaluated directly on the nanometre vibration (not as a difference of ~10 m
    # lengths).
    gen_map = torch.Generator().manual_seed(1)
    gmap = torch.randn(st.gauge0_m.shape[0], 18, dtype=torch.float64, generator=gen_map)
    table_t, psi_t = gen.mapped_operands(gmap)
    mapped = (table_t @ psi_t[:, j0 : j0 + k]).transpose(1, 2)  # the surrogate's product
    w = 2.0 * math.pi * st.vib_freq_hz
    amp = st.vib_amplitude_m * st.vib_mean_factor
    disp = amp * torch.sin(t[..., None, None] * w + st.vib_phase_rad[:, None])  # [B, k, N, 3]
    ref = (disp.flatten(-2) @ st.gauge_jac_t) @ gmap
    assert float(ref.abs().max()) > 1e-10
    np.testing.assert_allclose(mapped, ref, rtol=0, atol=1e-18)


def test_rotated_dots_by_components_match_an_exact_rotation():
    """GEN's component form of (Rᵀ v)·b, steps last, against scipy's exact rotation of the
    rotation vector (Rᵀ v is v turned by −θ), for arcsecond rotations; the series is exact to
    θ⁴ ~ 1e-20, so only rounding of the ~10 m baselines remains."""
    from scipy.spatial.transform import Rotation

    from fullsim.gen import rotated_dots

    rng = np.random.default_rng(11)
    B, G, k = 3, 4, 6
    v = rng.standard_normal((B, G, 3))
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    theta = 5e-6 * rng.standard_normal((B, k, 3))
    b = 10.0 * rng.standard_normal((B, G, k, 3))
    rot = Rotation.from_rotvec(-theta.reshape(-1, 3)).as_matrix().reshape(B, k, 3, 3)
    ref = np.einsum("bkij,bgj,bgki->bgk", rot, v, b)  # [B, G, k]
    t = torch.as_tensor
    out = rotated_dots(
        tuple(t(v[:, :, c, None]) for c in range(3)),
        tuple(t(theta[:, None, :, c]) for c in range(3)),
        tuple(t(b[..., c]) for c in range(3)),
    )
    np.testing.assert_allclose(out.numpy(), ref, rtol=0.0, atol=1e-13)


def test_still_spacecraft_block_and_step_gen_equal_the_direct_formulas(statics):
    """Without vibration (the narrow-angle and calibration set-ups) both GENs take their
    short path; it must give the direct formulas' rocking-only truth too."""
    for su, make in ((statics[0], "step"), (statics[1], "block")):
        st = su.static._replace(vib_amplitude_m=0.0)
        if make == "step":
            frac = (torch.arange(st.n_sub, dtype=torch.float64) + 0.5) / st.n_sub
            t = st.t0_tile_s[:, None] + (5 + frac) * st.step_s
            g = StepGen(st, su.geometry)(5)
            centre = st.t0_tile_s + 5.5 * st.step_s
        else:
            t = st.t0_tile_s[:, None] + (torch.arange(3, 6, dtype=torch.float64) + 0.5) * st.step_s
            g = BlockGen(st, 10, su.geometry)(3, 3)
            t, centre = t[:, 1:2], t[:, 1]
            g = g._replace(delay_m=g.delay_m[:, 1:2], gauge_m=g.gauge_m[:, 1])
        ref_delay, ref_gauge = _direct(st, su.geometry, t, centre)
        np.testing.assert_allclose(g.delay_m, ref_delay, rtol=0, atol=1e-14)
        np.testing.assert_allclose(g.gauge_m, ref_gauge, rtol=0, atol=4e-15)
