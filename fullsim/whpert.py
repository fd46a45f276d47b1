"""Step 3, WHPERT's random inputs (model §8): keyed per-observation streams, random walks, fixed
errors and the field-dependent delay-line calibration error (model §15.1).

In: the run seed, the configuration's error section, the observations of a batch (ids, tiles,
times, field offsets).  Out: blocks of standard normals per observation and millisecond
(tensors ``[B, K, ...]``), random-walk values at any millisecond, the fixed delay-line zero
points and the per-observation uncalibrated error.  The detector part of WHPERT (Poisson
photons, readout noise) is applied in :mod:`fullsim.white` from normals drawn here.

Reproducibility: each observation has its own generator per purpose (``stream(seed,
"white.<purpose>", obs_id)``), advanced block by block in time, so an observation's numbers do
not depend on the batch it runs in, and switching one error off leaves the others' numbers
unchanged.

Random walks (choice, also in docs/model.md): per channel (38 gauges, 3 delay lines), the walk
is Brownian with variance σ_w² Δt / T_w (σ_w = 0.8 nm, T_w = 5 h), zero at each tile start.
Its values at the start and the end of every scheduled slot of the tile are drawn first, in
time order, from a per-tile stream (so consecutive observations of a tile connect whatever the
batching); inside an observation the walk is an exact Brownian bridge between those anchors on
knots every ``walk_knot_ms`` (100 ms), interpolated linearly in between.  The omitted wander
below the knot spacing is σ_w √(0.1 s / 5 h) ≈ 2 pm.  In the ``mission`` mode a mission-long
walk, continuous across tiles, is added: its value at each tile start is the running sum over
earlier tiles of their end values plus the gap increments.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from fullsim.mission.rng import stream, streams

if TYPE_CHECKING:  # annotations only: fullsim.batch imports this module
    from fullsim.batch import BatchSetup

__all__ = [
    "N_GAUGE",
    "N_LINES",
    "N_WALK",
    "WALK_KNOT_MS",
    "WalkBridge",
    "metrology",
    "gauge_metrology",
    "line_metrology",
    "gauge_errors_mapped",
    "mapped_white_factor",
    "ObsNoise",
    "delay_line_zero_points_m",
    "walk_anchors",
    "uncalibrated_error_m",
    "field_error_m",
    "RandomField",
]

N_GAUGE = 38
N_LINES = 3
N_WALK = N_GAUGE + N_LINES
WALK_KNOT_MS = 100


def delay_line_zero_points_m(seed: int, sigma_m: float) -> np.ndarray:
    """Fixed zero points of the three delay-line metrologies ``[3]`` (science, guide A, B)."""
    return stream(seed, "delay_line.zero").normal(0.0, 1.0, N_LINES) * sigma_m


def _slot_times(slots: np.ndarray, sched, lead_in_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Start of the simulated span (lead-in) and end of integration of each slot ; tile time."""
    per = sched.slew_s + sched.integration_s
    start = sched.guide_acquisition_s + slots * per + sched.slew_s - lead_in_s
    return start, start + lead_in_s + sched.integration_s


def _tile_end_s(sched) -> float:
    return sched.guide_acquisition_s + sched.max_targets * (sched.slew_s + sched.integration_s)


def _tile_walk(seed: int, tile: int, sched, lead_in_s: float, sigma2_per_s: float) -> np.ndarray:
    """Anchors ``[max_targets, 2, N_WALK]`` (start, end of each slot) and tile-end value.

    The tile-end value is drawn first so that the mission-mode sum needs only one draw per
    earlier tile; the slot anchors are then a Brownian bridge from 0 to it, in time order.
    """
    g = stream(seed, "walk.tile", tile)
    t_end = _tile_end_s(sched)
    w_end = g.standard_normal(N_WALK) * math.sqrt(sigma2_per_s * t_end)
    s0, s1 = _slot_times(np.arange(sched.max_targets), sched, lead_in_s)
    times = np.stack([s0, s1], axis=1).reshape(-1)
    anchors = np.empty((len(times), N_WALK))
    t_prev, w_prev = 0.0, np.zeros(N_WALK)
    z = g.standard_normal((len(times), N_WALK))
    for i, t in enumerate(times):
        t = max(t, t_prev)
        frac = (t - t_prev) / (t_end - t_prev) if t_end > t_prev else 1.0
        mean = w_prev + frac * (w_end - w_prev)
        var = sigma2_per_s * (t - t_prev) * (t_end - t) / (t_end - t_prev) if t_end > t_prev else 0
        w_prev = mean + z[i] * math.sqrt(max(var, 0.0))
        t_prev = t
        anchors[i] = w_prev
    return anchors.reshape(sched.max_targets, 2, N_WALK), w_end


def walk_anchors(
    seed: int,
    tile_ids: np.ndarray,
    slots: np.ndarray,
    t_tile_s: np.ndarray,
    cfg,
    all_tile_starts_s: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Random-walk values at the start and end of each observation's simulated span.

    Parameters
    ----------
    seed : int
        Run seed.
    tile_ids, slots, t_tile_s : ndarray[B]
        Tile, slot within the tile and tile start of each observation.
    cfg : Config
        Resolved configuration (errors, schedule, instrument sections).
    all_tile_starts_s : ndarray[n_tiles], optional
        Start time of every tile of the mission, needed in the ``mission`` walk mode.

    Returns
    -------
    start, end : ndarray[B, N_WALK]
        Walk values (metres) of the 38 gauges then the 3 delay lines.
    """
    e = cfg.errors
    sched = cfg.schedule
    lead_in_s = cfg.instrument.lead_in_ms * 1e-3
    scale = np.concatenate(
        [np.full(N_GAUGE, e.gauge_walk_m), np.full(N_LINES, e.delay_line_walk_m)]
    )
    # Work in units of σ_w per √T_w, scaled per channel at the end.
    sigma2_per_s = 1.0 / e.walk_reference_s
    start = np.empty((len(tile_ids), N_WALK))
    end = np.empty((len(tile_ids), N_WALK))
    cache: dict[int, np.ndarray] = {}
    for i, (tile, slot) in enumerate(zip(tile_ids.tolist(), slots.tolist(), strict=True)):
        if tile not in cache:
            cache[tile] = _tile_walk(seed, tile, sched, lead_in_s, sigma2_per_s)[0]
        start[i], end[i] = cache[tile][slot]
    if e.walk_mode == "mission":
        if all_tile_starts_s is None:
            raise ValueError("errors.walk_mode = 'mission' needs the start time of every tile")
        offset = _mission_offsets(seed, all_tile_starts_s, sched, lead_in_s, sigma2_per_s)
        start += offset[tile_ids]
        end += offset[tile_ids]
    return start * scale, end * scale


def _mission_offsets(seed, tile_starts, sched, lead_in_s, sigma2_per_s) -> np.ndarray:
    """Mission-walk value at each tile start: sum of earlier tiles' walks and gap increments."""
    n = len(tile_starts)
    t_end = _tile_end_s(sched)
    ends = np.stack([_tile_walk(seed, k, sched, lead_in_s, sigma2_per_s)[1] for k in range(n)])
    gaps = np.diff(tile_starts) - t_end
    if (gaps < 0).any():
        raise ValueError(
            "tiles overlap: the mission walk needs tiles in time order without overlap"
        )
    g = stream(seed, "walk.mission")
    inc = g.standard_normal((n - 1, N_WALK)) * np.sqrt(sigma2_per_s * gaps)[:, None]
    out = np.zeros((n, N_WALK))
    out[1:] = np.cumsum(ends[:-1] + inc, axis=0)
    return out


class WalkBridge:
    """Random-walk values of the 41 channels (38 gauges, 3 delay lines) inside a batch.

    The walk is anchored at the start and end of each observation's simulated span
    (:func:`walk_anchors`); :meth:`advance` draws the next knot as an exact
    Brownian bridge towards the end anchor, and :meth:`at` interpolates linearly between knots.
    """

    def __init__(self, start: Tensor, end: Tensor, sigma_per_sqrt_s: Tensor, span_s: float):
        self.prev, self.end, self.sig, self.span_s = start, end, sigma_per_sqrt_s, span_s
        self.t_prev = 0.0
        self.next, self.t_next = start, 0.0

    def advance(self, t_next_s: float, z: Tensor) -> None:
        """Move the knot window to [current knot, ``t_next_s``] with bridge normals ``z[B, 41]``."""
        self.prev, self.t_prev = self.next, self.t_next
        t_a, t_b, t_e = self.t_prev, t_next_s, self.span_s
        if t_b < t_e:
            frac = (t_b - t_a) / (t_e - t_a)
            sd = self.sig * math.sqrt((t_b - t_a) * (t_e - t_b) / (t_e - t_a))
            self.next = self.prev + frac * (self.end - self.prev) + sd * z
        else:
            self.next = self.end
        self.t_next = t_b

    def at(self, t_s: float) -> Tensor:
        """Walk values ``[B, 41]`` at ``t_s`` (seconds from the span start) inside the window."""
        w = (t_s - self.t_prev) / (self.t_next - self.t_prev)
        return self.prev + w * (self.next - self.prev)

    def at_many(self, t_s: Tensor) -> Tensor:
        """Walk values ``[B, n, 41]`` at the times ``t_s [n]`` (s), all inside the window."""
        w = (t_s - self.t_prev) / (self.t_next - self.t_prev)
        return self.prev[:, None] + w[None, :, None] * (self.next - self.prev)[:, None]


@dataclass
class ObsNoise:
    """Per-observation keyed generators of standard normals for a batch.

    ``draw(name, shape)`` returns the next ``shape`` normals of stream ``white.<name>`` of every
    observation, stacked as a float64 tensor ``[B, *shape]``; successive calls continue each
    observation's stream, so blocks drawn in time order give the same numbers whatever the
    batch.  ``draw_ragged`` draws a different count per observation (science readouts).
    """

    obs_ids: np.ndarray
    seed: int
    device: torch.device
    prefix: str = "white"
    _gens: dict = field(default_factory=dict, init=False, repr=False)

    def _streams(self, name: str) -> list[np.random.Generator]:
        if name not in self._gens:
            # One generator per observation, all seeded at once (streams: ~5 µs each, where
            # one stream() costs ~60 µs, a tenth of a surrogate task at τ = 100 ms).
            self._gens[name] = streams(self.seed, f"{self.prefix}.{name}", self.obs_ids)
        return self._gens[name]

    def _fills(self, name: str) -> list:
        """The generators' bound ``standard_normal`` methods (the per-call lookups cost ~0.1
        µs of the ~0.8 µs a call costs, and the surrogate makes ~80 000 calls a batch)."""
        key = ("fill", name)
        if key not in self._gens:
            self._gens[key] = [g.standard_normal for g in self._streams(name)]
        return self._gens[key]

    def acquisition(self) -> np.ndarray:
        """Standard normals ``[B, 3]`` of the fringe-acquisition offsets (one lock each)."""
        return np.stack(
            [g.standard_normal(3) for g in streams(self.seed, "acquisition", self.obs_ids)]
        )

    def draw(self, name: str, shape: tuple[int, ...]) -> torch.Tensor:
        """The next ``shape`` normals of every observation, ``[B, *shape]``."""
        out = np.empty((len(self.obs_ids), *shape))
        for fill, row in zip(self._fills(name), list(out), strict=True):  # rows' views at once
            fill(out=row)
        return torch.from_numpy(out).to(self.device)

    def draw_ragged(self, name: str, counts: np.ndarray, shape: tuple[int, ...]) -> torch.Tensor:
        """``counts[b]`` draws of ``shape`` for observation b, zero-padded: ``[B, max, *shape]``."""
        out = np.zeros((len(self.obs_ids), max(int(counts.max()), 1), *shape))
        for b, g in enumerate(self._streams(name)):
            if counts[b]:
                g.standard_normal(out=out[b, : counts[b]])
        return torch.from_numpy(out).to(self.device)


class RandomField:
    """A smooth random field g over the unit disk (normalised FoR), zero mean, unit RMS (15.1).

    Random Fourier features: g(x) ∝ Σ_k cos(ω_k·x + φ_k) with ω_k ~ N(0, 1/ℓ²) (a Gaussian
    covariance of correlation length ℓ), 512 features; the mean and RMS over the disk are
    measured on a fine grid and removed, so g has zero mean and unit RMS over the FoR.  Drawn
    once per mission from the stream ``uncalibrated.field``.
    """

    def __init__(self, seed: int, corr_length: float, n_features: int = 512):
        g = stream(seed, "uncalibrated.field")
        self.omega = g.normal(0.0, 1.0 / corr_length, (n_features, 2))
        self.phi = g.uniform(0.0, 2.0 * np.pi, n_features)
        n = 401
        x, y = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
        inside = x * x + y * y <= 1.0
        raw = self._raw(x[inside], y[inside])
        self.mean = raw.mean()
        self.rms = np.sqrt(np.mean((raw - self.mean) ** 2))

    def _raw(self, x: np.ndarray, y: np.ndarray, chunk: int = 8192) -> np.ndarray:
        # In chunks of points: the full [points, features] array would be ~0.5 GB.
        x, y = np.asarray(x, np.float64).ravel(), np.asarray(y, np.float64).ravel()
        out = np.empty(len(x))
        for a in range(0, len(x), chunk):
            arg = np.multiply.outer(x[a : a + chunk], self.omega[:, 0])
            arg += np.multiply.outer(y[a : a + chunk], self.omega[:, 1])
            out[a : a + chunk] = np.cos(arg + self.phi).sum(axis=-1)
        return out

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """g at normalised offsets (x, y), |(x, y)| ≤ 1."""
        return (self._raw(np.asarray(x), np.asarray(y)) - self.mean) / self.rms


def uncalibrated_error_m(
    cfg, seed: int, offset_az: np.ndarray, offset_el: np.ndarray
) -> np.ndarray:
    """Field-dependent science delay-line calibration error per observation (model §15.1), metres.

    cubic: σ_u (δφ_az³ + δθ_el³); random: σ_u g(δφ_az, δθ_el); none: 0.  The offsets are the
    normalised body-frame offsets of the schedule (``offset_az``, ``offset_el``).
    """
    e = cfg.errors
    if e.uncalibrated_form == "none" or e.uncalibrated_sigma_m == 0.0:
        return np.zeros(len(offset_az))
    if e.uncalibrated_form == "cubic":
        return e.uncalibrated_sigma_m * (offset_az**3 + offset_el**3)
    g = _random_field(int(seed), float(e.uncalibrated_corr_length))
    return e.uncalibrated_sigma_m * g(offset_az, offset_el)


@functools.lru_cache(maxsize=4)
def _random_field(seed: int, corr_length: float) -> RandomField:
    """The mission's random field, built once per process (its normalisation takes seconds)."""
    return RandomField(seed, corr_length)


def metrology(
    setup: BatchSetup,
    gauge_true_m: Tensor,
    line_m: Tensor,
    roll_true_rad: Tensor,
    walk_m: Tensor,
    z_gauge: Tensor,
    z_line: Tensor,
    z_roll: Tensor,
    white_scale: float = 1.0,
) -> tuple[Tensor, Tensor, Tensor]:
    """WHPERT's metrology errors (model §8): measured gauges, delay-line lengths and roll.

    :func:`gauge_metrology` and :func:`line_metrology` together.

    Parameters
    ----------
    setup : fullsim.batch.BatchSetup
        The batch (its configuration, delay-line offsets and roll error are read).
    gauge_true_m : Tensor[B, 38]
        True gauge lengths, m (or ``[B, k, 38]`` for k steps at once; every argument then has
        the same time axis).
    line_m : Tensor[B, 3]
        True delay-line settings (science, guide A, guide B), m.
    roll_true_rad : Tensor[B]
        True roll relative to the scheduled attitude, rad.
    walk_m : Tensor[B, 41]
        Random-walk values of the step (gauges, then delay lines), m.
    z_gauge, z_line, z_roll : Tensor
        Standard normals ``[B, 38]``, ``[B, 3]``, ``[B]``.
    white_scale : float
        Factor on every white error: 1 at 1 ms, 1/√(τ / 1 ms) in the surrogate (model §12).

    Returns
    -------
    gauge_meas_m, line_meas_m, roll_meas_rad : Tensor
        Measured values; the delay-line ones include the fixed zero points and, for the
        science line, the field-dependent calibration error.
    """
    gauge = gauge_metrology(setup, gauge_true_m, walk_m[..., :N_GAUGE], z_gauge, white_scale)
    line, roll = line_metrology(
        setup, line_m, roll_true_rad, walk_m[..., N_GAUGE:], z_line, z_roll, white_scale
    )
    return gauge, line, roll


def gauge_metrology(
    setup: BatchSetup, gauge_true_m: Tensor, walk_m: Tensor, z_gauge: Tensor, white_scale: float
) -> Tensor:
    """Measured gauge lengths ``[B, (k,) 38]`` (m): truth + white error + walk ``walk_m``
    (the 38 gauge channels), with the white error σ_gauge · white_scale · z."""
    return gauge_true_m + (setup.cfg.errors.gauge_white_m * white_scale) * z_gauge + walk_m


def line_metrology(
    setup: BatchSetup,
    line_m: Tensor,
    roll_true_rad: Tensor,
    walk_m: Tensor,
    z_line: Tensor,
    z_roll: Tensor,
    white_scale: float,
) -> tuple[Tensor, Tensor]:
    """Measured delay lines ``[B, (k,) 3]`` (m) and roll ``[B, (k)]`` (rad) of
    :func:`metrology`; ``walk_m`` holds the three delay-line walk channels."""
    e = setup.cfg.errors
    white = (e.delay_line_white_m * white_scale) * z_line
    # A time axis ([B, k, ...], the surrogate's blocks) broadcasts the per-observation offsets.
    offset = setup.line_offset if line_m.dim() == 2 else setup.line_offset[:, None]
    line = line_m + offset + white + walk_m
    roll_sigma = setup.sig_roll * white_scale if e.roll else 0.0
    return line, roll_true_rad + roll_sigma * z_roll


def mapped_white_factor(gauge_map: Tensor) -> tuple[Tensor, Tensor]:
    """The law of the mapped gauge white errors in its own dimension (the surrogate, model §12).

    Mapped by W = ``gauge_map`` ``[38, P]``, white gauge errors σ z (z ~ N(0, I₃₈)) become
    σ z W, a Gaussian of covariance σ² WᵀW and rank r (W's nonzero columns).  With the thin QR
    factorisation of those columns, W = Q R (Q ``[38, r]`` orthonormal, R upper triangular
    with a positive diagonal, which makes it unique),
    WᵀW = RᵀR, so σ w R with w ~ N(0, I_r) has exactly the same law: r normals per step
    instead of 38, and a K = r product instead of K = 38.

    Parameters
    ----------
    gauge_map : Tensor[38, P]
        DP's linear map of the gauges (:meth:`fullsim.dp.Processing.gauge_map`); its zero
        columns (padding) stay zero in the factor.

    Returns
    -------
    q : Tensor[38, r]
        Orthonormal columns: z = w Qᵀ lifts mapped normals to 38 gauges with z W = w R (used
        by the step-by-step test reference to feed the same errors through explicit gauges).
    factor : Tensor[r, P]
        R, scattered back to W's columns.

    Raises
    ------
    ValueError
        If W's nonzero columns are not linearly independent (the factor would not be
        triangular with a nonzero diagonal; not the case for any geometry the model allows).
    """
    used = gauge_map.abs().amax(dim=0) > 0.0
    q, r = torch.linalg.qr(gauge_map[:, used])
    # The thin QR of a full-rank matrix is unique once R's diagonal is positive: the signs are
    # fixed here, so every LAPACK (CPU or CUDA) gives the same factor to rounding.
    sign = torch.where(r.diagonal() < 0.0, -1.0, 1.0).to(r.dtype)
    q, r = q * sign, r * sign[:, None]
    diag = r.diagonal().abs()
    if not float(diag.min()) > 1e-9 * float(diag.max()):
        raise ValueError(
            "the gauge map's columns are linearly dependent (|diag R| from "
            f"{float(diag.min()):.3e} to {float(diag.max()):.3e}): no reduced white-error factor"
        )
    factor = gauge_map.new_zeros(r.shape[0], gauge_map.shape[1])
    factor[:, used] = r
    return q, factor


def gauge_errors_mapped(
    setup: BatchSetup, white_factor: Tensor, rest_t_m: Tensor, w_gauge: Tensor,
    white_scale: float,
) -> Tensor:  # fmt: skip
    """The gauges' white errors of :func:`metrology` under DP's linear map, added to the rest of
    the mapped measurement, steps last.

    Parameters
    ----------
    setup : fullsim.batch.BatchSetup
    white_factor : Tensor[r, P]
        R of :func:`mapped_white_factor`: the white errors σ z W are drawn as σ w R.
    rest_t_m : Tensor[B, P, k]
        The rest of the mapped gauges of the steps (the surrogate's: vibration, walks and the
        linearisation offset, one product per chunk), steps last, m.
    w_gauge : Tensor[B, k, r]
        Standard normals (the stream ``gauge_mapped``), in the order they are drawn.
    white_scale : float
        As in :func:`metrology`.

    Returns
    -------
    Tensor[B, P, k]
        rest_t_m + ((σ_gauge · white_scale · w) @ R)ᵀ, m; one batched product per observation,
        so no row depends on the batch size.
    """
    sigma = setup.cfg.errors.gauge_white_m * white_scale
    mapped_t = (sigma * white_factor).T.expand(w_gauge.shape[0], -1, -1)  # [B, P, r]
    return torch.baddbmm(rest_t_m, mapped_t, w_gauge.transpose(1, 2))


def field_error_m(field_error, offset_az: np.ndarray, offset_el: np.ndarray) -> np.ndarray:
    """A user-defined field-dependent science delay-line error at the given offsets, checked.

    Parameters
    ----------
    field_error : callable
        ``field_error(offset_az, offset_el) -> metres`` of the normalised body-frame offsets.
    offset_az, offset_el : ndarray[N]
        Normalised offsets of the science stars (schedule columns; |offset| ≤ 1 in the FoR).

    Returns
    -------
    ndarray[N]
        The error, metres; :class:`ValueError` unless finite and one value per observation.
    """
    az = np.asarray(offset_az, dtype=np.float64)
    el = np.asarray(offset_el, dtype=np.float64)
    v = np.asarray(field_error(az, el), dtype=np.float64)
    if v.shape != az.shape or not np.isfinite(v).all():
        raise ValueError(
            f"field_error must return {len(az)} finite values (metres), one per observation; "
            f"got shape {v.shape}"
        )
    return v
