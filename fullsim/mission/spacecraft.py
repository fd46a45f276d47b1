"""The spacecraft (model §4): geometry table, laser gauges, as-built offsets and truth motions.

In: a design name, the run seed, tile ids, times since the tile start (s), scheduled attitudes.
Out: the fiducial table (design positions in the body frame, roles, baselines, the 38 gauges),
gauge lengths of any set of positions, as-built offsets, the rocking angles and the true
attitude, corner-cube vibration displacements and the true roll seen by the roll estimator.
GEN (truth) reads everything here; DP (``fullsim.structure``) reads only the design table, the
gauge list and the rotation convention.

Conventions and choices (where model §4 leaves room):

- Body frame as model §1: x̂ along the siderostat bench, ẑ boresight, ŷ = ẑ × x̂.  An attitude
  matrix R maps body vectors to inertial ones.
- Small rotations are parameterised by (roll, pitch, yaw) = (a, b, c) about body (x̂, ŷ, ẑ)
  with R_small = R_x(a) R_y(b) R_z(c) (intrinsic x-y'-z'', right-handed, active), exact for any
  angle; :func:`angles_from_rotation` inverts it.  The true attitude is
  R_true = R_sched R_small, so a body vector v points along R_sched (R_small v).  With one
  nonzero angle R_small is the exact rotation about that body axis.
- The roll estimator measures the roll angle ``a`` of R_sched^T R_true in this same
  convention (:func:`roll_angle`); DP's attitude fit uses the same parameterisation, so the
  measured roll and the fitted roll are one quantity.
- Rocking: slot k = floor(t/T) from the tile start rotates about axis k mod 3 (x̂, ŷ, ẑ, x̂...).
  The shape sin(2x) sin²(x) peaks at x = π/3 with value 3√3/8 = 0.649519...; the model writes the
  normaliser as 0.6495 (the same number to its four digits).  The code divides by the exact
  3√3/8 so the peak is A exactly (0.6495 would make it A (1 + 2.9e-5)).  Angle, rate and
  second derivative all vanish at the slot ends, so the motion is smooth across switches.
  Times before the tile start fall in negative slots with the same rule (floor, mod 3).
- Corner-cube vibration: the 36 frequencies are a property of the structure, drawn once per
  mission (stream ``spacecraft.vibration.freq``); the phases are drawn per tile (stream
  ``spacecraft.vibration.phase``, key tile id) and the sinusoids are evaluated at the time since
  the tile start, so the motion is continuous through every observation of a tile and
  independent of the batch.
- As-built offsets: N(0, σ) per coordinate for the 12 fiducials, one draw per mission from
  stream ``spacecraft.as_built`` (kites included: the metrology frame is fixed to the kites by
  DP, see ``fullsim.structure``).
- Gauge order: for each kite K1..K4, kite to S1..S7 (28); kite pairs K1K2, K1K3, K1K4, K2K3,
  K2K4, K3K4 (6); each kite to the roll fiducial (4).  Each gauge is (first, second) fiducial
  index; its length is |x_second − x_first|.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from fullsim.mission.rng import stream

__all__ = [
    "Geometry",
    "DESIGNS",
    "SIM_CLASSIC",
    "ROCK_SHAPE_PEAK",
    "gauge_lengths",
    "incidence_matrix",
    "as_built_offsets_m",
    "as_built_positions_m",
    "small_rotation",
    "angles_from_rotation",
    "rocking_angles",
    "rocking_components",
    "rocking_rotation",
    "true_attitude",
    "roll_angle",
    "vibration_frequencies_hz",
    "vibration_phases_rad",
    "vibration_m",
]

# Peak of sin(2x) sin²(x) (at x = π/3); model §4 quotes it as 0.6495.
ROCK_SHAPE_PEAK = 3.0 * math.sqrt(3.0) / 8.0

SIDEROSTAT_ROLES = (
    "science_siderostat",
    "guide_a_siderostat",
    "guide_b_siderostat",
    "spare_siderostat",
)
BASELINE_NAMES = ("science", "guide_a", "guide_b")


@dataclass(frozen=True, eq=False)
class Geometry:
    """One spacecraft design: the fiducial table, its baselines, gauges and frame constraints.

    Attributes
    ----------
    name : str
        Design name (the key in :data:`DESIGNS`).
    fiducials : tuple[str, ...]
        Fiducial names, length N (12 for ``sim_classic``).
    roles : tuple[str, ...]
        Role of each fiducial: one of ``science_siderostat``, ``guide_a_siderostat``,
        ``guide_b_siderostat``, ``spare_siderostat``, ``kite``, ``roll_fiducial``.
    design_m : ndarray[N, 3]
        Design positions in the body frame, metres (read-only).
    baselines : tuple[tuple[int, int], ...]
        (start, end) fiducial indices of the science, guide A and guide B interferometers, in
        that order; B = x_end − x_start.
    gauges : tuple[tuple[int, int], ...]
        (first, second) fiducial indices of each laser gauge, length M (38).
    frame_fixed : tuple[tuple[int, int], ...]
        Six (fiducial index, axis 0/1/2) coordinates held at their design values by the
        structure solution; they tie the body frame to the kites.
    """

    name: str
    fiducials: tuple[str, ...]
    roles: tuple[str, ...]
    design_m: np.ndarray
    baselines: tuple[tuple[int, int], ...]
    gauges: tuple[tuple[int, int], ...]
    frame_fixed: tuple[tuple[int, int], ...]

    @property
    def n_fiducials(self) -> int:
        """Number of fiducials N."""
        return len(self.fiducials)

    @property
    def n_gauges(self) -> int:
        """Number of laser gauges M."""
        return len(self.gauges)

    def index(self, name: str) -> int:
        """Index of a fiducial by name."""
        return self.fiducials.index(name)

    @property
    def gauge_array(self) -> np.ndarray:
        """Gauge endpoints as an int64 array ``[M, 2]``."""
        return np.asarray(self.gauges, dtype=np.int64)

    @property
    def baseline_array(self) -> np.ndarray:
        """Baseline (start, end) indices as an int64 array ``[3, 2]``."""
        return np.asarray(self.baselines, dtype=np.int64)

    @property
    def design_baselines_m(self) -> np.ndarray:
        """Design baseline vectors in the body frame ``[3, 3]`` (science, guide A, guide B), m."""
        b = self.baseline_array
        return self.design_m[b[:, 1]] - self.design_m[b[:, 0]]

    @property
    def design_baseline_lengths_m(self) -> np.ndarray:
        """Design baseline lengths ``[3]`` (science, guide A, guide B), m."""
        return np.linalg.norm(self.design_baselines_m, axis=-1)


def _make_geometry(
    name: str,
    table: list[tuple[str, float, float, float, str]],
    baselines: dict[str, tuple[str, str]],
    frame_fixed: list[tuple[str, int]],
) -> Geometry:
    names = tuple(row[0] for row in table)
    roles = tuple(row[4] for row in table)
    design = np.array([row[1:4] for row in table], dtype=np.float64)
    design.setflags(write=False)
    kites = [i for i, r in enumerate(roles) if r == "kite"]
    sids = [i for i, r in enumerate(roles) if r in SIDEROSTAT_ROLES]
    rolls = [i for i, r in enumerate(roles) if r == "roll_fiducial"]
    gauges = [(k, s) for k in kites for s in sids]
    gauges += list(itertools.combinations(kites, 2))
    gauges += [(k, r) for r in rolls for k in kites]
    return Geometry(
        name=name,
        fiducials=names,
        roles=roles,
        design_m=design,
        baselines=tuple(
            (names.index(baselines[b][0]), names.index(baselines[b][1])) for b in BASELINE_NAMES
        ),
        gauges=tuple(gauges),
        frame_fixed=tuple((names.index(f), axis) for f, axis in frame_fixed),
    )


# model §4 table ("SIM Classic"-like; approximate, the flight geometry is not public).
SIM_CLASSIC = _make_geometry(
    "sim_classic",
    [
        ("S1", -5.00, +0.05, 0.00, "science_siderostat"),
        ("S2", -3.80, -0.05, 0.00, "guide_a_siderostat"),
        ("S3", -2.20, +0.05, 0.00, "guide_b_siderostat"),
        ("S4", 0.00, -0.05, 0.00, "spare_siderostat"),
        ("S5", +2.20, +0.05, 0.00, "guide_b_siderostat"),
        ("S6", +3.80, -0.05, 0.00, "guide_a_siderostat"),
        ("S7", +5.00, +0.05, 0.00, "science_siderostat"),
        ("K1", -3.50, 0.00, 2.50, "kite"),
        ("K2", +3.50, 0.00, 2.50, "kite"),
        ("K3", 0.00, +3.00, 3.50, "kite"),
        ("K4", 0.00, -3.00, 3.00, "kite"),
        ("R", 0.00, +1.00, 0.50, "roll_fiducial"),
    ],
    baselines={"science": ("S1", "S7"), "guide_a": ("S2", "S6"), "guide_b": ("S3", "S5")},
    # K1 fixes the translation, K2's (y, z) the rotations about ẑ and ŷ (K2 − K1 is along x̂),
    # K3's z the rotation about the K1-K2 line (K3 sits 3 m to +ŷ of it, so z moves 3 m/rad).
    frame_fixed=[("K1", 0), ("K1", 1), ("K1", 2), ("K2", 1), ("K2", 2), ("K3", 2)],
)

DESIGNS: dict[str, Geometry] = {"sim_classic": SIM_CLASSIC}


def gauge_lengths(positions_m: Tensor, geometry: Geometry = SIM_CLASSIC) -> Tensor:
    """Lengths of the laser gauges for given fiducial positions.

    Parameters
    ----------
    positions_m : Tensor[..., N, 3]
        Fiducial positions (any common frame), metres, float64.
    geometry : Geometry
        The design whose gauge list is used.

    Returns
    -------
    Tensor[..., M]
        Gauge lengths |x_second − x_first|, metres.
    """
    # One matmul with the ±1/0 incidence matrix gives exact differences (adding zeros rounds
    # nothing, in any order or blocking) at a fraction of the cost of fancy indexing; the
    # [..., 3, M] layout avoids torch's slow reductions over a last dimension of size 3.  One
    # 2-D product over the batch's rows: half the time of a batched one of [3, N] matrices.
    inc = _incidence_t(geometry, positions_m.device)
    rows = positions_m.transpose(-1, -2).reshape(-1, positions_m.shape[-2])  # [(...) 3, N]
    diff = (rows @ inc).view(*positions_m.shape[:-2], 3, inc.shape[-1])
    sq = diff * diff
    return torch.sqrt(sq[..., 0, :] + sq[..., 1, :] + sq[..., 2, :])


_INCIDENCE: dict[tuple, Tensor] = {}


def incidence_matrix(geometry: Geometry) -> np.ndarray:
    """Gauge incidence ``[M, N]``: +1 at each gauge's second fiducial, −1 at its first."""
    g = geometry.gauge_array
    out = np.zeros((geometry.n_gauges, geometry.n_fiducials))
    out[np.arange(len(g)), g[:, 1]] = 1.0
    out[np.arange(len(g)), g[:, 0]] = -1.0
    return out


def _incidence_t(geometry: Geometry, device: torch.device) -> Tensor:
    key = (geometry.gauges, geometry.n_fiducials, str(device))
    if key not in _INCIDENCE:
        _INCIDENCE[key] = torch.tensor(incidence_matrix(geometry).T.copy(), device=device)
    return _INCIDENCE[key]


def as_built_offsets_m(seed: int, sigma_m: float, n_fiducials: int = 12) -> np.ndarray:
    """As-built minus design positions, fixed for the mission (model §4).

    Parameters
    ----------
    seed : int
        Run seed (stream ``spacecraft.as_built``).
    sigma_m : float
        Standard deviation per coordinate, metres (model default: 3 µm).
    n_fiducials : int
        Number of fiducials N.

    Returns
    -------
    ndarray[N, 3]
        Offsets in the body frame, metres.
    """
    return stream(seed, "spacecraft.as_built").normal(0.0, 1.0, (n_fiducials, 3)) * sigma_m


def as_built_positions_m(geometry: Geometry, seed: int, sigma_m: float) -> np.ndarray:
    """True (as-built) fiducial positions ``[N, 3]`` in the body frame, metres."""
    return geometry.design_m + as_built_offsets_m(seed, sigma_m, geometry.n_fiducials)


def small_rotation(angles_rad: Tensor) -> Tensor:
    """Rotation matrix of (roll, pitch, yaw): R = R_x(a) R_y(b) R_z(c), exact.

    Parameters
    ----------
    angles_rad : Tensor[..., 3]
        (a, b, c) about body x̂, ŷ, ẑ, radians.

    Returns
    -------
    Tensor[..., 3, 3]
        The rotation (body vectors of the rotated frame to the reference frame).
    """
    c = torch.cos(angles_rad)
    s = torch.sin(angles_rad)
    ca, cb, cc = c.unbind(-1)
    sa, sb, sc = s.unbind(-1)
    sa_sb = sa * sb
    ca_sb = ca * sb
    rows = (
        cb * cc, -cb * sc, sb,
        ca * sc + sa_sb * cc, ca * cc - sa_sb * sc, -sa * cb,
        sa * sc - ca_sb * cc, sa * cc + ca_sb * sc, ca * cb,
    )  # fmt: skip
    return torch.stack(rows, dim=-1).unflatten(-1, (3, 3))


def angles_from_rotation(R: Tensor) -> Tensor:
    """Inverse of :func:`small_rotation`: (roll, pitch, yaw) ``[..., 3]`` of ``R[..., 3, 3]``.

    Valid for |pitch| < π/2 (always the case for the small rotations here).
    """
    roll = torch.atan2(-R[..., 1, 2], R[..., 2, 2])
    pitch = torch.asin(torch.clamp(R[..., 0, 2], -1.0, 1.0))
    yaw = torch.atan2(-R[..., 0, 1], R[..., 0, 0])
    return torch.stack([roll, pitch, yaw], dim=-1)


def rocking_angles(
    t_since_tile_start_s: Tensor, amplitude_rad: float, slot_s: float = 20.0
) -> Tensor:
    """Truth rocking angles (roll, pitch, yaw) at given times since the tile start (model §4).

    Parameters
    ----------
    t_since_tile_start_s : Tensor[...]
        Times since the tile start, seconds, float64.
    amplitude_rad : float
        Peak angle A, radians (model default: 1″).
    slot_s : float
        Slot length T, seconds (model default: 20 s).

    Returns
    -------
    Tensor[..., 3]
        Small angles about body x̂, ŷ, ẑ; only the axis of the current slot is nonzero.

    Notes
    -----
    θ(s) = A / (3√3/8) · sin(2πs/T) sin²(πs/T), s the time since the start of slot
    k = floor(t/T), axis k mod 3.
    """
    theta, axis = _rocking_angle(t_since_tile_start_s, amplitude_rad, slot_s)
    axes = torch.arange(3, dtype=theta.dtype, device=theta.device)
    return torch.where(axis[..., None] == axes, theta[..., None], 0.0)


def rocking_components(
    t_since_tile_start_s: Tensor, amplitude_rad: float, slot_s: float = 20.0
) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`rocking_angles` as its three components, each shaped like the times (the same
    numbers, without a last axis of 3)."""
    theta, axis = _rocking_angle(t_since_tile_start_s, amplitude_rad, slot_s)
    return tuple(torch.where(axis == float(c), theta, 0.0) for c in range(3))


def _rocking_angle(t: Tensor, amplitude_rad: float, slot_s: float) -> tuple[Tensor, Tensor]:
    """The rocking angle θ(s) of the current slot and its axis index (0, 1, 2 as floats)."""
    k = torch.floor(t / slot_s)
    x = (t - k * slot_s) * (math.pi / slot_s)
    sx = torch.sin(x)
    theta = torch.sin(2.0 * x) * sx * sx * (amplitude_rad / ROCK_SHAPE_PEAK)
    return theta, torch.remainder(k, 3.0)


def rocking_rotation(
    t_since_tile_start_s: Tensor, amplitude_rad: float, slot_s: float = 20.0
) -> Tensor:
    """R_rock ``[..., 3, 3]``: the exact rotation about the current slot's body axis."""
    return small_rotation(rocking_angles(t_since_tile_start_s, amplitude_rad, slot_s))


def true_attitude(
    R_sched: Tensor, t_since_tile_start_s: Tensor, amplitude_rad: float, slot_s: float = 20.0
) -> Tensor:
    """True attitude R_true = R_sched R_rock (body to inertial).

    Parameters
    ----------
    R_sched : Tensor[..., 3, 3]
        Scheduled attitude; broadcasts against the times (e.g. ``[B, 1, 3, 3]`` with ``[B, T]``).
    t_since_tile_start_s : Tensor[...]
        Times since the tile start, seconds.
    amplitude_rad, slot_s : float
        Rocking amplitude (rad) and slot length (s).

    Returns
    -------
    Tensor[..., 3, 3]
    """
    return R_sched @ rocking_rotation(t_since_tile_start_s, amplitude_rad, slot_s)


def roll_angle(R_sched: Tensor, R_true: Tensor) -> Tensor:
    """True roll about body x̂ of R_true relative to R_sched (what the roll estimator sees).

    Parameters
    ----------
    R_sched, R_true : Tensor[..., 3, 3]
        Scheduled and true attitudes (body to inertial).

    Returns
    -------
    Tensor[...]
        Roll angle ``a`` of R_rel = R_schedᵀ R_true in the (roll, pitch, yaw) convention of
        :func:`small_rotation`, radians.  The measurement adds the caller's white error.
    """
    # Only the last column of R_rel is needed: R_rel[:, 2] = R_schedᵀ (R_true ẑ).
    col = (R_sched * R_true[..., :, 2:3]).sum(dim=-2)
    return torch.atan2(-col[..., 1], col[..., 2])


def vibration_frequencies_hz(
    seed: int, fmin_hz: float = 800.0, fmax_hz: float = 1200.0, n_fiducials: int = 12
) -> np.ndarray:
    """Corner-cube vibration frequencies ``[N, 3]`` (Hz), uniform in [fmin, fmax], per mission."""
    return stream(seed, "spacecraft.vibration.freq").uniform(fmin_hz, fmax_hz, (n_fiducials, 3))


def vibration_phases_rad(seed: int, tile_ids, n_fiducials: int = 12) -> np.ndarray:
    """Vibration phases ``[B, N, 3]`` (rad), uniform in [0, 2π), one draw per tile.

    Parameters
    ----------
    seed : int
        Run seed (stream ``spacecraft.vibration.phase``, key tile id).
    tile_ids : array-like of int, shape [B]
        Tile of each observation; observations of one tile get the same phases.
    n_fiducials : int
        Number of fiducials N.
    """
    tiles = np.asarray(tile_ids, dtype=np.int64).reshape(-1)
    out = np.empty((tiles.size, n_fiducials, 3), dtype=np.float64)
    cache: dict[int, np.ndarray] = {}
    for i, tile in enumerate(tiles.tolist()):
        if tile not in cache:
            g = stream(seed, "spacecraft.vibration.phase", tile)
            cache[tile] = g.uniform(0.0, 2.0 * np.pi, (n_fiducials, 3))
        out[i] = cache[tile]
    return out


def vibration_m(t_s: Tensor, freq_hz: Tensor, phase_rad: Tensor, amplitude_m: float) -> Tensor:
    """Corner-cube vibration displacements (truth), A sin(2π f t + φ) per fiducial coordinate.

    Parameters
    ----------
    t_s : Tensor[B, T]
        Times since the tile start, seconds (keeps 2π f t small so float64 keeps the phase).
    freq_hz : Tensor[N, 3]
        Frequencies, Hz.
    phase_rad : Tensor[B, N, 3]
        Phases of each observation's tile, radians.
    amplitude_m : float
        Amplitude, metres (model default: 1 nm).

    Returns
    -------
    Tensor[B, T, N, 3]
        Displacements in the body frame, metres.
    """
    arg = (2.0 * math.pi) * t_s[:, :, None, None] * freq_hz + phase_rad[:, None]
    return amplitude_m * torch.sin(arg)
