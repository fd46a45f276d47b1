"""Grid solution (model §13): Gauss–Newton with per-tile elimination.

In: the delay-measurement table (docs/schemas.md), the a-priori catalog, the catalog epoch and
optionally the a-priori schedule (for the tiles' body axes).  Out: a :class:`GridSolution`
(scipy style: status, message, iterations, χ², formal errors, timings) with the estimated five
parameters of every observed star and the three (or four) parameters of every tile.

Method:

1. Model ``d = L x̂_tile · u_star(t) + C_tile`` (:mod:`gridfit.model`), weights 1/σ², start
   from the a-priori catalog, the scheduled baselines and C = 0.
2. Each iteration linearises the model, whitens it, and eliminates each tile's parameters by
   projecting its rows on the orthogonal complement of its tile columns (batched QR over all
   tiles, padded to the largest tile): the reduced normal matrix is Σ_t Aᵀ(I − P_t)A.
3. The reduced star system is sparse: two stars are coupled only if a tile observed both.
   The stars are put in a nested-dissection order of that co-observation graph (separating
   rings of stars last, leaves of ~50 stars first) and the matrix is factorised exactly by a
   supernodal (multifrontal) Cholesky (:mod:`gridfit.supernodal`).
4. The six-fold gauge freedom (a rigid rotation of the frame and a uniform spin) is fixed by
   six hard constraints of no net rotation and no net spin relative to the a-priori catalog,
   solved exactly as a bordered (Lagrange) system.  The matrix factorised is N + G_E G_Eᵀ with
   G_E the six gauge modes restricted to the patch's stars: it is positive definite and
   keeps the factor's structure (the patch is one supernode's stars, their diagonal block
   is dense anyway), and six further border unknowns make the result exact.
5. Tile updates are back-substituted; iterate until the largest update is below the
   tolerance: star angles in µas, proper motions in µas/yr, and each tile's update by the
   largest change it makes in its modelled delays, as an angle over the baseline (δd/L; for
   the offset alone δC/L).  Measuring the tiles through their delays, not their raw angles,
   is deliberate: a tile with few, clustered targets has a combination of angle and offset
   that its data hardly fix (formal error ~1 mas); that combination jitters between
   iterations at the float64 floor of 10 m delays (1 ulp ≈ 2e-15 m ≈ 4e-5 µas) times its
   formal error, ~0.01 µas, and can never go below 1e-3 µas, while its effect on every delay
   (all the stars ever see) is at the floor.  The raw tile-angle and offset updates are
   reported in ``extra["update_breakdown_uas"]``.
   Only the first step factorises; later steps are chord steps: the right-hand side (the
   exact gradient of the current state) is new, the factorised matrix is reused, so the
   fixed point is that of Newton's iteration.  After the 0.1″ first step the Jacobian
   changes by ~1e-6 relative, so a chord step contracts as well as a Newton step does; a
   chord step that shrinks the update by less than :data:`CHORD_CONTRACTION` makes the next
   step factorise again (``extra["steps"]`` lists which were which).
6. Formal errors: the diagonal of the constrained covariance (the inverse of the bordered
   normal matrix), from the selected inverse of the factor plus the low-rank border terms;
   tile errors include their correlation with the stars of the tile.  A converged solution
   factorises once more at its final state and final weights for them (that step, below the
   tolerance, is not applied); one stopped at ``max_iterations`` uses its last factorisation.

Choices where model §13 leaves room: see :mod:`gridfit.model` for the parameterisation.  The
no-net-rotation/spin conditions are Σ_i M_iᵀ Δ_i = 0 over the observed stars with uniform
weights, Δ_i = (Δλ cos β_apriori, Δβ) of the positions at t_ref (and the proper-motion
differences for the spin), M_i the 2×3 map from a rotation vector to (δλ*, δβ): the standard
Hipparcos/Gaia frame conditions.  Tiles with no more observations than parameters carry no
information on the stars and are left out (listed in ``excluded_tiles``); stars with fewer than
``min_obs_per_star`` observations, or a network that is not connected, are errors.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from tqdm.auto import tqdm

from fullsim.mission.delayfile import usable_observations, validate_delays
from fullsim.mission.sky import MAS_RAD, UAS_RAD, catalog_params, east_north, unit_vector
from gridfit._threads import blas_threads as _blas_threads
from gridfit.model import (
    apply_star_update,
    model_and_partials,
    model_delays,
    observation_trig,
    orbit_trig,
    orthonormal_axes,
    rotate_axes,
    rotation_angles,
)
from gridfit.supernodal import (
    NotPositiveDefiniteError,
    SupernodalCholesky,
    Supernodes,
    graph_supernodes,
    nested_dissection,
)

__all__ = ["GridSolution", "GridFitError", "solve", "gauge_modes", "BASELINE_OPTIONS"]

BASELINE_OPTIONS = ("fixed", "global", "per_tile")
STAR_COLUMNS = ("lon", "lat", "pm_lon", "pm_lat", "plx")
#: A chord step (the last factorisation reused) must shrink the largest update at least this much,
#: else the next step factorises again.
CHORD_CONTRACTION = 0.1
#: The formal errors reuse the last factorisation (at the final weights) when the solution has
#: moved less than this since its linearisation point (the sum of the steps' largest updates as
#: the convergence test measures them: star parameters and tile delays over the baseline): the
#: partials then differ by < 5e-10 relative (100 µas = 4.8e-10 rad), far below any digit the
#: formal errors are quoted to; else the converged state is factorised once more.
FORMAL_REUSE_UAS = 100.0
#: The excess-noise cycles stop when the converged solution's χ²/dof, with the weights it was
#: made with, is within this of 1 (the condition that defines ε): the weights, the solution
#: and its factorisation then agree.  On χ², not on ε: where ε ≪ σ, ε moves by 1e-6 to 4e-5
#: from one cycle to the next from the solution's tolerance alone while χ² does not (a bound
#: on ε there never settled), and χ² is what the weights must honour.  The solution's own
#: tolerance leaves χ²/dof ~1e-7 of noise.
CHI2_SETTLED = 5e-7
#: A cycle whose ε moved by more than this (relative) is iterated with the old factorisation
#: (chord steps) to LOOSE_FACTOR × the tolerance only: the next ε depends on the solution to
#: second order, and the weights will move again.  A smaller move factorises at the new
#: weights, which are final unless a later cycle moves ε again: that factorisation then serves
#: the formal errors too.
EPS_FACTORISE_BELOW = 1e-2
LOOSE_FACTOR = 100.0
GAUGE_TEXT = (
    "no net rotation and no net spin relative to the a-priori catalog "
    "(six constraints, uniform weights over the {n} observed stars)"
)


class GridFitError(ValueError):
    """The grid solution cannot be computed from these inputs (message says why)."""


@dataclass
class GridSolution:
    """Result of :func:`solve` (in the manner of ``scipy.optimize.OptimizeResult``).

    Units: star parameters as in :func:`fullsim.mission.sky.catalog_params` (rad, rad, rad/yr,
    rad/yr, rad); formal errors of (λ*, β, μ_λ*, μ_β, ϖ) in rad, rad, rad/yr, rad/yr, rad, with
    λ* = λ cos β; tile parameters (rot_y rad, rot_z rad, offset m, length m).
    """

    status: int
    success: bool
    message: str
    iterations: int
    chi2: float
    chi2_reduced: float
    dof: int
    n_observations: int
    n_stars: int
    n_tiles: int
    max_last_update_uas: float
    update_history_uas: list
    chi2_history: list
    condition: dict
    timings: dict
    gauge: str
    baseline_length: str
    t_ref_s: float
    star_id: np.ndarray
    params: np.ndarray
    formal_errors: np.ndarray
    star_n_obs: np.ndarray
    tile_id: np.ndarray
    tile_n_obs: np.ndarray
    tile_params: np.ndarray
    tile_formal_errors: np.ndarray
    global_length_m: float
    global_length_sigma_m: float
    obs_id: np.ndarray
    residuals_m: np.ndarray
    excluded_tiles: np.ndarray
    n_obs_flagged: int
    excess_noise_m: float = 0.0
    chi2_reduced_formal: float = float("nan")
    extra: dict = field(default_factory=dict)

    def catalog_frame(self, catalog: pd.DataFrame | None = None) -> pd.DataFrame:
        """The estimated catalog (catalog schema of docs/schemas.md) with formal errors.

        Parameters
        ----------
        catalog : DataFrame, optional
            A catalog to take ``is_guide`` and ``mag`` from (matched by ``star_id``).
        """
        p, s = self.params, self.formal_errors
        df = pd.DataFrame(
            {
                "star_id": self.star_id.astype(np.int64),
                "lon_rad": p[:, 0],
                "lat_rad": p[:, 1],
                "pm_lon_mas_per_yr": p[:, 2] / MAS_RAD,
                "pm_lat_mas_per_yr": p[:, 3] / MAS_RAD,
                "plx_mas": p[:, 4] / MAS_RAD,
                "sigma_lon_uas": s[:, 0] / UAS_RAD,
                "sigma_lat_uas": s[:, 1] / UAS_RAD,
                "sigma_pm_lon_uas_per_yr": s[:, 2] / UAS_RAD,
                "sigma_pm_lat_uas_per_yr": s[:, 3] / UAS_RAD,
                "sigma_plx_uas": s[:, 4] / UAS_RAD,
                "n_obs": self.star_n_obs.astype(np.int64),
            }
        )
        if catalog is not None:
            extra = catalog.set_index("star_id").reindex(self.star_id)
            pos = 1
            for col in ("is_guide", "mag"):
                if col in extra.columns:
                    df.insert(pos, col, extra[col].to_numpy())
                    pos += 1
        return df

    def tiles_frame(self) -> pd.DataFrame:
        """The estimated tile parameters with formal errors, one row per tile fitted."""
        t, s = self.tile_params, self.tile_formal_errors
        return pd.DataFrame(
            {
                "tile_id": self.tile_id.astype(np.int64),
                "n_obs": self.tile_n_obs.astype(np.int64),
                "rot_y_rad": t[:, 0],
                "rot_z_rad": t[:, 1],
                "offset_m": t[:, 2],
                "length_m": t[:, 3],
                "sigma_rot_y_uas": s[:, 0] / UAS_RAD,
                "sigma_rot_z_uas": s[:, 1] / UAS_RAD,
                "sigma_offset_m": s[:, 2],
                "sigma_length_m": s[:, 3],
            }
        )


def gauge_modes(params: np.ndarray) -> np.ndarray:
    """The six gauge modes (rotation, spin) in the star-update space.

    Parameters
    ----------
    params : ndarray[N, 5]
        Star parameters; their positions define the local frames.

    Returns
    -------
    G : ndarray[5 N, 6]
        Columns 0–2: a rotation about the ecliptic x, y, z axes by 1 rad
        (δλ* = ε·q̂, δβ = −ε·p̂); columns 3–5: a spin of 1 rad/yr (the same on μ_λ*, μ_β).
        Rows in star-major order (star i's five updates at rows 5i..5i+4).
    """
    p, q = east_north(params[:, 0], params[:, 1])
    n = len(params)
    G = np.zeros((n, 5, 6))
    G[:, 0, 0:3] = q
    G[:, 1, 0:3] = -p
    G[:, 2, 3:6] = q
    G[:, 3, 3:6] = -p
    return G.reshape(5 * n, 6)


@dataclass
class _Network:
    """Index structures of one problem, built once (internal)."""

    n_s: int
    n_t: int
    n_max: int
    star_obs: np.ndarray  # [n_obs] internal star index of each observation
    tile_obs: np.ndarray  # [n_obs] internal tile index
    slot_obs: np.ndarray  # [n_obs] position inside its tile
    slots: np.ndarray  # [n_t, n_max] observation index or n_obs (padding)
    node_start: np.ndarray  # [K + 1] stars of each supernode (new numbering)
    sn: Supernodes  # the factor's structure over the 5 n_s star unknowns
    patch_node: int  # the supernode whose stars are the gauge patch
    pair_t: np.ndarray  # pair contributions (tile, i, j) with s_i >= s_j, sorted by uid
    pair_i: np.ndarray
    pair_j: np.ndarray
    pair_uid: np.ndarray
    uniq_sa: np.ndarray  # unique star pairs (s_a >= s_b)
    uniq_sb: np.ndarray
    group_starts: np.ndarray  # first contribution of each unique pair
    targets: list  # per supernode: (k, uid array, flat index array [u, 25]) in its column block


#: Stars per nested-dissection leaf.  On the nominal grid (one BLAS thread, AMD EPYC): 25 stars
#: 7.5 GFLOP per factorisation, 0.39 s factor + 0.75 s selected inverse (more, smaller calls);
#: 50 stars 7.6 GFLOP, 0.30 + 0.57 s; 100 stars 8.7 GFLOP, 0.28 + 0.61 s; 200 stars 12.7 GFLOP,
#: 0.38 + 0.82 s.
LEAF_STARS = 50
#: Each separator leaves at least this fraction of its set on either side (the narrowest
#: breadth-first level within the range): wider than an even split, so that a level much
#: narrower than the middle one can be taken (nominal grid: 7.6 GFLOP at 0.25, 12.8 at 0.35).
SEPARATOR_BALANCE = 0.25
#: The gauge patch: the supernode with the most stars, which must have at least this many
#: (six gauge modes need a few stars spread over the sky to be fixed well; else the leaves are
#: made larger).
MIN_PATCH_STARS = 16


def _node_targets(usa, usb, node_start, sn: Supernodes) -> list:
    """Where each unique star pair's 5×5 block goes in the supernodes' column blocks.

    A pair (s_a ≥ s_b) belongs to the supernode of s_b, row s_a (its own stars, then the stars
    below it), column s_b: ``(k, pair ids, flat indices [u, 25])`` in the C-order block of
    shape (5 (s_k + r_k), 5 s_k).
    """
    comps = np.arange(5)
    node_b = np.searchsorted(node_start, usb, side="right") - 1
    targets = []
    for k in range(len(node_start) - 1):
        u_idx = np.flatnonzero(node_b == k)
        stars = sn.index[k][::5] // 5  # own stars, then the stars below
        la = np.searchsorted(stars, usa[u_idx])
        if np.any(la >= len(stars)) or np.any(stars[np.minimum(la, len(stars) - 1)] != usa[u_idx]):
            raise AssertionError("a co-observed pair fell outside the factor's structure")
        lb = usb[u_idx] - node_start[k]
        ncols = 5 * int(node_start[k + 1] - node_start[k])
        rows = 5 * la[:, None, None] + comps[None, :, None]
        cols = 5 * lb[:, None, None] + comps[None, None, :]
        targets.append((k, u_idx, (rows * ncols + cols).reshape(-1, 25)))
    return targets


def _build_network(
    star_obs0: np.ndarray,
    tile_obs: np.ndarray,
    n_s: int,
    n_t: int,
    star_ids: np.ndarray,
) -> tuple[_Network, np.ndarray]:
    """Order the stars by nested dissection and precompute the pair structure.

    Returns the network (with stars renumbered) and ``perm`` with ``perm[new] = old``.
    """
    n_obs = len(star_obs0)
    order = np.argsort(tile_obs, kind="stable")
    counts = np.bincount(tile_obs, minlength=n_t)
    starts = np.concatenate([[0], np.cumsum(counts)])
    slot_sorted = np.arange(n_obs) - starts[tile_obs[order]]
    slot_obs = np.empty(n_obs, dtype=np.int64)
    slot_obs[order] = slot_sorted
    n_max = int(counts.max())
    slots = np.full((n_t, n_max), n_obs, dtype=np.int64)
    slots[tile_obs, slot_obs] = np.arange(n_obs)

    # Co-observation graph: stars i, j linked when a tile observed both.
    # As B Bᵀ of the star × tile incidence B: the same links as listing every pair of every
    # tile, from a sparse product instead of (n_t, n_max, n_max) temporaries.
    valid = slots < n_obs
    inc = coo_matrix((np.ones(n_obs), (star_obs0, tile_obs)), shape=(n_s, n_t)).tocsr()
    adj = (inc @ inc.T).tocsr()
    n_comp, labels = connected_components(adj, directed=False)
    if n_comp > 1:
        sizes = np.bincount(labels)
        small = np.argsort(sizes)[:-1]
        lonely = star_ids[np.isin(labels, small)]
        raise GridFitError(
            f"the observation network is not connected: {n_comp} separate parts of "
            f"{sorted(sizes.tolist(), reverse=True)[:8]} stars (no tile links them); stars "
            f"outside the largest part include {', '.join(str(int(x)) for x in lonely[:8])}. "
            "The grid needs one linked network of overlapping fields"
        )
    # The gauge patch is one supernode's stars, the largest: where no supernode has
    # MIN_PATCH_STARS (a long, thin network cut into small pieces), the leaves are doubled
    # until one has (at worst one supernode of every star).
    leaf = LEAF_STARS
    while True:
        perm, node_start, parent = nested_dissection(adj, leaf, SEPARATOR_BALANCE)
        n_node = np.diff(node_start)
        if n_node.max() >= min(MIN_PATCH_STARS, n_s):
            break
        leaf *= 2
    k_patch = int(len(n_node) - 1 - np.argmax(n_node[::-1]))  # most stars; the latest if tied
    inv = np.empty(n_s, dtype=np.int64)
    inv[perm] = np.arange(n_s)
    star_obs = inv[star_obs0]
    sn = graph_supernodes(adj, perm, node_start, parent, width=5)

    # Pair contributions (t, i, j) with s_i >= s_j inside each tile.
    si = np.where(valid, np.append(star_obs, -1)[slots], -1)
    a = si[:, :, None]
    b = si[:, None, :]
    m = (a >= 0) & (b >= 0) & (a >= b)
    pt, pi, pj = np.nonzero(m)
    sa, sb = si[pt, pi], si[pt, pj]
    key = sa * n_s + sb
    if n_s <= np.iinfo(np.uint16).max:
        # The stable order by (s_a, s_b) as two stable radix sorts of 16-bit keys: the same
        # permutation as a stable sort of ``key``, in ~0.6 of its time.
        order = np.argsort(sb.astype(np.uint16), kind="stable")
        order = order[np.argsort(sa[order].astype(np.uint16), kind="stable")]
    else:
        order = np.argsort(key, kind="stable")
    pt, pi, pj, key = pt[order], pi[order], pj[order], key[order]
    # The keys are sorted: the unique pairs start where the key changes (np.unique would sort
    # them again).
    new_pair = np.concatenate([[True], key[1:] != key[:-1]])
    group_starts = np.flatnonzero(new_pair)
    uid = np.cumsum(new_pair) - 1
    uniq = key[group_starts]
    usa, usb = uniq // n_s, uniq % n_s
    targets = _node_targets(usa, usb, node_start, sn)
    net = _Network(
        n_s=n_s,
        n_t=n_t,
        n_max=n_max,
        star_obs=star_obs,
        tile_obs=tile_obs,
        slot_obs=slot_obs,
        slots=slots,
        node_start=node_start,
        sn=sn,
        patch_node=k_patch,
        pair_t=pt,
        pair_i=pi,
        pair_j=pj,
        pair_uid=uid.astype(np.int64),
        uniq_sa=usa,
        uniq_sb=usb,
        group_starts=group_starts.astype(np.int64),
        targets=targets,
    )
    return net, perm


def _chunks(group_starts: np.ndarray, n_total: int, size: int) -> list[tuple[int, int, int, int]]:
    """Contribution ranges cut at unique-pair boundaries: (c0, c1, u0, u1)."""
    out = []
    n_u = len(group_starts)
    u0 = 0
    while u0 < n_u:
        c0 = int(group_starts[u0])
        u1 = int(np.searchsorted(group_starts, c0 + size, side="right"))
        u1 = max(u1, u0 + 1)
        c1 = int(group_starts[u1]) if u1 < n_u else n_total
        out.append((c0, c1, u0, u1))
        u0 = u1
    return out


@dataclass
class _Linear:
    """One linearisation, whitened and padded per tile (internal)."""

    At: np.ndarray  # [n_t, n_max, 5]
    U: np.ndarray  # [n_t, n_max, p]  orthonormal basis of the tile columns
    R: np.ndarray  # [n_t, p, p]
    rt: np.ndarray  # [n_t, n_max] whitened residuals
    gt: np.ndarray | None  # [n_t, n_max] whitened global-length column
    Tt: np.ndarray  # [n_t, n_max, p] unwhitened tile columns
    chi2: float


def solve(
    delays: pd.DataFrame,
    catalog: pd.DataFrame,
    t_ref_s: float,
    schedule: pd.DataFrame | None = None,
    *,
    baseline_length: str = "fixed",
    tolerance_uas: float = 1e-3,
    max_iterations: int = 10,
    formal_errors: bool = True,
    diagnostics: bool = True,
    excess_noise: bool = False,
    min_obs_per_star: int = 6,
    exclude_flags: int = 0b011,
    progress: bool = False,
    chunk_pairs: int = 50_000,
    blas_threads: int | None = 1,
) -> GridSolution:
    """Solve the global grid (model §13).

    Parameters
    ----------
    delays : DataFrame
        Delay-measurement table (docs/schemas.md); ``true_*`` columns are never read.
    catalog : DataFrame
        A-priori catalog (catalog schema) holding every observed star: the starting point
        and the reference of the no-net-rotation/spin conditions.
    t_ref_s : float
        Catalog reference epoch, seconds from mission start.
    schedule : DataFrame, optional
        A-priori schedule; its ``boresight_*`` columns give the tiles' ẑ axes (else ẑ is
        the mean target direction made perpendicular to B_reg).
    baseline_length : {"fixed", "global", "per_tile"}
        Design length (default, model §13), one global length parameter, or a length per tile
        (diagnostic only: it frees each tile's scale).
    tolerance_uas : float
        Stop when the largest update is below this: star parameters in µas (µas/yr), tile
        parameters by the largest change they make in any of their modelled delays, as an
        angle over the baseline (δd/L in µas; for the offset this is δC/L).
    max_iterations : int
        Gauss–Newton iterations at most.
    formal_errors : bool
        Compute the formal errors (selected inverse); without them they are NaN.
    excess_noise : bool
        Estimate one excess noise ε per observation from the fit's own residuals (the ε ≥ 0
        for which χ² with weights 1/(σ² + ε²) equals its degrees of freedom), refit with those
        weights, and report ε and the formal errors that follow from them.  Off: weights
        1/σ² as in model §13.  See docs/model/13_grid_solution.md, "Excess noise".
    diagnostics : bool
        Estimate the condition number and the gauge-mode Rayleigh quotients (a few dozen
        extra solves).
    min_obs_per_star : int
        Fewer observations of a star is an error (five parameters need redundancy).
    exclude_flags : int
        Observations with any of these flag bits are left out (lock loss, closure).
    progress : bool
        Show tqdm progress bars.
    chunk_pairs : int
        Pair contributions assembled at once (memory: ~400 bytes each); the default keeps a
        chunk's arrays (~20 MB) near the cache, which is faster than larger chunks.
    blas_threads : int or None
        BLAS threads during the solve (``None``: the library default).  One by default: the
        blocks are small enough that threads gain little, and on a shared machine they can
        cost a factor of four (see :mod:`gridfit._threads`).

    Returns
    -------
    GridSolution

    Raises
    ------
    ValueError
        Bad inputs (see :func:`fullsim.mission.delayfile.validate_delays`), too few observations
        of a star,
        a network that is not connected, or a normal matrix that is not positive definite
        (:class:`GridFitError`, naming the star).
    """
    with _blas_threads(blas_threads):
        return _solve(
            delays,
            catalog,
            t_ref_s,
            schedule,
            baseline_length=baseline_length,
            tolerance_uas=tolerance_uas,
            max_iterations=max_iterations,
            formal_errors=formal_errors,
            diagnostics=diagnostics,
            excess_noise=excess_noise,
            min_obs_per_star=min_obs_per_star,
            exclude_flags=exclude_flags,
            progress=progress,
            chunk_pairs=chunk_pairs,
        )


@dataclass
class _Problem:
    """What one grid solution reads and never changes (internal).

    Observations are the usable ones of tiles with more observations than tile parameters,
    in delay-file order; stars in the network's band order; tiles sorted by id.
    """

    d: pd.DataFrame  # the fitted rows of the delay table
    t_ref_s: float
    n_tp: int  # parameters per tile (3, or 4 with a per-tile length)
    has_global: bool  # one global baseline-length parameter
    small: np.ndarray  # tile ids left out (too few observations)
    n_flagged: int
    tile_ids: np.ndarray  # [n_t]
    tile_obs: np.ndarray  # [n_obs] tile index of each observation
    star_ids: np.ndarray  # [n_s]
    star_n_obs: np.ndarray  # [n_s]
    net: _Network
    t_obs: np.ndarray  # [n_obs] s
    delay_obs: np.ndarray  # [n_obs] m
    w_obs: np.ndarray  # [n_obs] 1/σ, 1/m
    length0: np.ndarray  # [n_t] design baseline length, m
    p_ap: np.ndarray  # [n_s, 5] a-priori parameters
    cos_ap: np.ndarray  # [n_s]
    axes0: tuple  # scheduled tile axes (x, y, z), each [n_t, 3]
    patch: np.ndarray  # [5 n_s] bool: parameters of the gauge patch's stars (one supernode)
    orbit: dict  # cos φ, sin φ of the orbit phase per observation (model_and_partials's r0, r1)
    chunk_pairs: int
    progress: bool

    @property
    def n_s(self) -> int:
        return len(self.star_ids)

    @property
    def n_t(self) -> int:
        return len(self.tile_ids)

    @property
    def n_obs(self) -> int:
        return len(self.d)

    @property
    def n_x(self) -> int:
        return 5 * self.n_s


@dataclass
class _State:
    """The solution being iterated (internal): star parameters and tile parameters."""

    params: np.ndarray  # [n_s, 5]
    rot: np.ndarray  # [n_t, 2] rad
    offset: np.ndarray  # [n_t] m
    length: np.ndarray  # [n_t] m
    g_length: float = 0.0  # global length correction, m ("global" option)


@dataclass
class _Factorised:
    """A factorised reduced matrix and what its steps and formal errors need (internal).

    Kept between Gauss–Newton iterations: later steps solve with it ("chord" steps) while
    it contracts well, and the formal errors and diagnostics read the last one.
    """

    fac: SupernodalCholesky  # Cholesky of N + G_E G_Eᵀ
    lin: _Linear  # the linearisation N was assembled from
    scale_cols: np.ndarray  # [6] column scale of the gauge modes (rad⁻¹ or yr/rad)
    GE: np.ndarray  # [5 n_s, 6] the scaled gauge modes on the patch (one supernode's stars)
    w_obs: np.ndarray  # [n_obs] the weights N was assembled with (1/m)
    border: dict  # the bordered system of the step that made it (formal errors, diagnostics)
    pairs: np.ndarray  # [n_u, 25] the 5×5 blocks of N per co-observed star pair (diagnostics)
    moved_uas: float = 0.0  # Σ of the largest updates applied since its linearisation point


@dataclass
class _Step:
    """One Gauss–Newton step's solution of the reduced, bordered system (internal)."""

    dxs: np.ndarray  # [n_s, 5] star updates
    dy: np.ndarray  # [n_t, n_tp] tile updates
    dg: float  # global length update, m
    full: bool  # True: N was assembled and factorised for this step; False: a chord step


def _solve(
    delays,
    catalog,
    t_ref_s,
    schedule,
    *,
    baseline_length,
    tolerance_uas,
    max_iterations,
    formal_errors,
    diagnostics,
    excess_noise,
    min_obs_per_star,
    exclude_flags,
    progress,
    chunk_pairs,
) -> GridSolution:
    """The body of :func:`solve` (same arguments): set up, iterate, finish."""
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    pb = _prepare(
        delays, catalog, t_ref_s, schedule, baseline_length=baseline_length,
        min_obs_per_star=min_obs_per_star, exclude_flags=exclude_flags, progress=progress,
        chunk_pairs=chunk_pairs,
    )  # fmt: skip
    timings["setup_s"] = time.perf_counter() - t_start
    st = _State(pb.p_ap.copy(), np.zeros((pb.n_t, 2)), np.zeros(pb.n_t), pb.length0.copy())
    it = _iterate(pb, st, max_iterations, tolerance_uas, timings)
    resid = _residuals(pb, st)  # of the converged state, read by both below
    chi2_formal = _chi2_reduced(pb, resid)
    eps_m, eps_settled = 0.0, True
    if excess_noise and it.status == 0:
        eps_m, it, eps_settled = _excess_noise_refit(
            pb, st, it, max_iterations, tolerance_uas, timings, resid
        )
    F = it.F
    stale = F is None or F.w_obs is not pb.w_obs  # no factorisation, or weights changed since
    far = F is not None and F.moved_uas > FORMAL_REUSE_UAS
    if (stale or (it.status == 0 and far)) and (formal_errors or diagnostics):
        # The formal errors are those of the converged state and the final weights: one
        # factorisation there (its step, below the tolerance, is not applied), unless the last
        # one was made at these weights within FORMAL_REUSE_UAS of this state.  A solution
        # stopped at max_iterations keeps the matrix of its last factorised step instead.
        it.F = _step(pb, st, _linearise(pb, st), timings, None)[1]
        it.kinds.append("final")
    sol = _finish(pb, st, it, baseline_length, formal_errors, diagnostics, timings, t_start)
    sol.excess_noise_m = eps_m
    sol.extra["excess_noise_settled"] = eps_settled
    if not eps_settled:
        sol.message += "; the excess noise did not settle (χ²/dof with it is not 1)"
    sol.chi2_reduced_formal = chi2_formal
    return sol


def _residuals(pb: _Problem, st: _State) -> np.ndarray:
    """Observed minus modelled delay of every fitted observation, m."""
    net = pb.net
    x, y, z, L = _tile_state(pb, st)
    to = net.tile_obs
    trig = observation_trig(st.params, net.star_obs, pb.t_obs, pb.orbit)
    dmod = model_delays(
        st.params[net.star_obs], pb.t_obs, pb.t_ref_s, x[to], L[to], st.offset[to], trig
    )
    return pb.delay_obs - dmod


def _dof(pb: _Problem) -> int:
    """Observations minus parameters, plus the six gauge constraints."""
    return int(pb.n_obs - (5 * pb.n_s + pb.n_tp * pb.n_t + int(pb.has_global)) + 6)


def _chi2_reduced(pb: _Problem, resid: np.ndarray) -> float:
    """χ²/dof of residuals ``resid`` (m, :func:`_residuals`) with the weights of the delay
    file (1/σ²)."""
    sigma = pb.d["sigma_m"].to_numpy(np.float64)
    dof = _dof(pb)
    return float(np.sum((resid / sigma) ** 2) / dof) if dof > 0 else float("nan")


def excess_noise_m(resid_m: np.ndarray, sigma_m: np.ndarray, dof: int) -> float:
    """The excess noise ε ≥ 0 for which Σ r²/(σ² + ε²) = dof (0 when χ² ≤ dof already).

    Parameters
    ----------
    resid_m, sigma_m : ndarray[N]
        Post-fit residuals and formal errors of the observations, m.
    dof : int
        Degrees of freedom of the fit (> 0).

    Returns
    -------
    float
        ε, m.  The left side falls monotonically with ε², so the root is unique; it is found
        by bisection on ε² to a relative 1e-10.
    """
    r2 = np.asarray(resid_m, np.float64) ** 2
    s2 = np.asarray(sigma_m, np.float64) ** 2
    if dof <= 0 or np.sum(r2 / s2) <= dof:
        return 0.0
    lo, hi = 0.0, float(np.sum(r2)) / dof  # at ε² = Σr²/dof the sum is already below dof
    while hi - lo > 1e-10 * hi:
        mid = 0.5 * (lo + hi)
        if np.sum(r2 / (s2 + mid)) > dof:
            lo = mid
        else:
            hi = mid
    return float(np.sqrt(0.5 * (lo + hi)))


def _excess_noise_refit(pb, st, it, max_iterations, tolerance_uas, timings, resid):
    """Alternate the excess-noise estimate and the weighted solution until they agree.

    The residuals of a converged solution give ε; the solution is iterated again with weights
    1/(σ² + ε²) from where it stands, and the cycle repeats until the converged solution's
    χ²/dof with its own weights is within :data:`CHI2_SETTLED` of 1 (or ε = 0 and χ² ≤ dof).
    ε is a fixed point that the cycles approach fast (each moves it ~10⁻⁴ of the move before, on
    the nominal grid), and it depends on the solution only to second order (χ² is stationary
    there), so a cycle whose ε moved by more than :data:`EPS_FACTORISE_BELOW` (relative) is
    iterated with the old factorisation (chord steps) to :data:`LOOSE_FACTOR` × the tolerance
    only, and a cycle with a smaller move factorises at its weights.  Those are final unless a
    later cycle moves ε again (then it factorises again); the formal errors read the last
    factorisation if it was made at the final weights near the converged state
    (:data:`FORMAL_REUSE_UAS`), else :func:`_solve` makes one there.

    Returns
    -------
    eps_m : float
        ε, m.
    it : _Iterations
    settled : bool
        False if the cycles ended (eight of them, or a solution that stopped at
        ``max_iterations``) without χ²/dof within :data:`CHI2_SETTLED` of 1.
    """
    sigma = pb.d["sigma_m"].to_numpy(np.float64)
    dof = _dof(pb)
    new = excess_noise_m(resid, sigma, dof)
    if new == 0.0:
        return 0.0, it, True  # χ² ≤ dof already: the weights and the factorisation stand
    eps, loose, settled, r = 0.0, False, False, resid
    for cycle in range(8):
        if cycle > 0:  # the first estimate is that of the residuals given
            r = _residuals(pb, st)
            new = excess_noise_m(r, sigma, dof)
        chi = float(np.sum((r * pb.w_obs) ** 2)) / dof  # with the weights of this solution
        settled = abs(chi - 1.0) <= CHI2_SETTLED or (new == 0.0 and eps == 0.0)
        if settled and not loose:
            break  # the weights, the solution and (if made here) the factorisation agree
        move = abs(new - eps) / max(new, eps, 1e-300)
        if not settled:
            # An estimate that falls to 0 sets the file's weights back (1/√σ² = 1/σ exactly).
            eps = new
            pb.w_obs = 1.0 / np.sqrt(sigma**2 + eps**2)
        loose = move > EPS_FACTORISE_BELOW and cycle < 7
        t0 = time.perf_counter()
        F = it.F if loose else None  # a small move: factorise at these weights
        tol = tolerance_uas * (LOOSE_FACTOR if loose else 1.0)
        nxt = _iterate(pb, st, max_iterations, tol, timings, F)
        nxt.iterations += it.iterations
        nxt.history = it.history + nxt.history
        nxt.breakdown = it.breakdown + nxt.breakdown
        nxt.chi2_hist = it.chi2_hist + nxt.chi2_hist
        nxt.kinds = it.kinds + nxt.kinds
        it = nxt
        timings["excess_noise_s"] = timings.get("excess_noise_s", 0.0) + time.perf_counter() - t0
        settled = False  # the solution moved: only the next estimate can say
        if it.status != 0:
            break
    return eps, it, settled


def _prepare(
    delays, catalog, t_ref_s, schedule, *, baseline_length, min_obs_per_star, exclude_flags,
    progress, chunk_pairs,
) -> _Problem:  # fmt: skip
    """Validate the inputs, select the observations, build the network and the tile axes."""
    if baseline_length not in BASELINE_OPTIONS:
        raise ValueError(
            f"baseline_length = {baseline_length!r}: allowed {', '.join(BASELINE_OPTIONS)}"
        )
    validate_delays(delays, catalog, schedule, exclude_flags)
    keep = usable_observations(delays, exclude_flags)
    n_flagged = int((~keep).sum())
    d_all = delays.loc[keep]
    if len(d_all) == 0:
        raise GridFitError("every observation is flagged; nothing to fit")
    n_tp = 4 if baseline_length == "per_tile" else 3
    has_global = baseline_length == "global"

    # Tiles: leave out those with no more observations than tile parameters.
    tile_ids_all, tile_counts = np.unique(d_all["tile_id"].to_numpy(), return_counts=True)
    small = tile_ids_all[tile_counts <= n_tp]
    d = d_all[~d_all["tile_id"].isin(small)]
    if len(d) == 0:
        raise GridFitError(f"no tile has more than {n_tp} observations; nothing to fit")
    tile_ids, first_obs, tile_obs = np.unique(
        d["tile_id"].to_numpy(), return_index=True, return_inverse=True
    )
    star_ids, star_obs0 = np.unique(d["star_id"].to_numpy(), return_inverse=True)
    n_t, n_s = len(tile_ids), len(star_ids)
    star_n_obs0 = np.bincount(star_obs0, minlength=n_s)
    net, perm = _build_network(star_obs0, tile_obs, n_s, n_t, star_ids)
    few = star_n_obs0 < min_obs_per_star
    if few.any():
        raise GridFitError(
            f"{int(few.sum())} star(s) have fewer than {min_obs_per_star} usable observations "
            f"(star_id {', '.join(str(int(s)) for s in star_ids[few][:8])}"
            f"{', ...' if few.sum() > 8 else ''}); five parameters per star need more"
        )
    star_ids = star_ids[perm]
    breg = d[["breg_x_m", "breg_y_m", "breg_z_m"]].to_numpy(np.float64)
    b_tile = breg[first_obs]
    length0 = np.linalg.norm(b_tile, axis=1)
    p_ap = catalog_params(catalog.set_index("star_id").loc[star_ids].reset_index())
    zb = _tile_boresights(schedule, tile_ids, b_tile, length0, p_ap, net, tile_obs)
    b0, b1 = net.node_start[net.patch_node], net.node_start[net.patch_node + 1]
    t_obs = d["t_mid_s"].to_numpy(np.float64)
    patch = np.zeros(5 * n_s, dtype=bool)
    patch[5 * b0 : 5 * b1] = True
    return _Problem(
        d=d, t_ref_s=t_ref_s, n_tp=n_tp, has_global=has_global, small=small,
        n_flagged=n_flagged, tile_ids=tile_ids, tile_obs=tile_obs, star_ids=star_ids,
        star_n_obs=star_n_obs0[perm], net=net,
        t_obs=t_obs, delay_obs=d["delay_m"].to_numpy(np.float64),
        w_obs=1.0 / d["sigma_m"].to_numpy(np.float64), length0=length0, p_ap=p_ap,
        cos_ap=np.cos(p_ap[:, 1]), axes0=orthonormal_axes(b_tile, zb), patch=patch,
        orbit=orbit_trig(t_obs),
        chunk_pairs=chunk_pairs, progress=progress,
    )  # fmt: skip


def _tile_boresights(schedule, tile_ids, b_tile, length0, p_ap, net, tile_obs) -> np.ndarray:
    """Each tile's ẑ axis: the schedule's boresight, else the mean target direction."""
    if schedule is not None:
        srows = schedule.drop_duplicates("tile_id").set_index("tile_id").loc[tile_ids]
        zb = srows[["boresight_x", "boresight_y", "boresight_z"]].to_numpy(np.float64)
        if np.any(np.abs(np.sum(b_tile * zb, axis=1)) > 1e-9 * length0):
            raise ValueError("the schedule's boresight is not perpendicular to B_reg in some tiles")
        return zb
    # Without a schedule, ẑ is the mean target direction of the tile (⊥ B_reg later).
    u_ap = unit_vector(p_ap[:, 0], p_ap[:, 1])
    zb = np.zeros((len(tile_ids), 3))
    np.add.at(zb, tile_obs, u_ap[net.star_obs])
    return zb


def _tile_state(pb: _Problem, st: _State):
    """The tiles' current axes (x, y, z) and baseline lengths."""
    x0, y0, z0 = pb.axes0
    x, y, z = rotate_axes(x0, y0, z0, st.rot[:, 0], st.rot[:, 1])
    return x, y, z, st.length + st.g_length


def _linearise(pb: _Problem, st: _State) -> _Linear:
    """Whitened residuals and partials about the current state, padded per tile."""
    net = pb.net
    x, y, z, L = _tile_state(pb, st)
    dmod, A, T = _model_rows(st.params, pb, x, y, z, L, st.offset)
    r = (pb.delay_obs - dmod) * pb.w_obs
    A *= pb.w_obs[:, None]
    T *= pb.w_obs[:, None]

    def pad(v):
        # Per-tile arrays [n_t, n_max, ...]; padding slots index an appended zero row.
        return np.concatenate([v, np.zeros((1,) + v.shape[1:])])[net.slots]

    At = pad(A)
    Tt = pad(T[:, : pb.n_tp])
    rt = pad(r)
    gt = pad(T[:, 3]) if pb.has_global else None
    U, R = np.linalg.qr(Tt)
    T_raw = Tt / np.append(pb.w_obs, 1.0)[net.slots][..., None]
    diagR = np.abs(np.diagonal(R, axis1=1, axis2=2))
    scale = np.linalg.norm(Tt, axis=1)
    bad = np.any(diagR <= 1e-10 * np.maximum(scale, 1e-300), axis=1)
    if bad.any():
        raise GridFitError(
            f"tile(s) {', '.join(str(int(t)) for t in pb.tile_ids[bad][:8])}: the observations "
            f"cannot determine the tile's {pb.n_tp} parameters (degenerate geometry)"
        )
    return _Linear(At, U, R, rt, gt, T_raw, float(r @ r))


def _project(U, v):
    """``v`` with each tile's component in the span of its tile columns removed."""
    return v - np.einsum("tip,tp->ti", U, np.einsum("tip,ti->tp", U, v))


def _star_sums(pb: _Problem, lin: _Linear, v: np.ndarray) -> np.ndarray:
    """Σ over each star's observations of its five partials times ``v`` (padded), ``[n_s, 5]``."""
    net = pb.net
    valid = net.slots < pb.n_obs
    sv = np.append(net.star_obs, 0)[net.slots][valid]
    out = np.zeros((pb.n_s, 5))
    for c in range(5):
        out[:, c] = np.bincount(sv, lin.At[..., c][valid] * v[valid], minlength=pb.n_s)
    return out


def _rhs(pb: _Problem, lin: _Linear):
    """The reduced right-hand side and the border terms of the global length (if any).

    Returns ``b_s`` [5 n_s] = Σ_t Ãᵀ(I − P_t) r and a dict with ``n_sg`` [5 n_s], ``n_gg`` and
    ``b_g`` (empty without a global length).
    """
    qr = _project(lin.U, lin.rt)
    b_s = _star_sums(pb, lin, qr)
    border = {}
    if pb.has_global:
        qg = _project(lin.U, lin.gt)
        border = dict(
            n_sg=_star_sums(pb, lin, qg).reshape(-1),
            n_gg=float(np.sum(lin.gt * qg)),
            b_g=float(np.sum(lin.gt * qr)),
        )
    return b_s.reshape(-1), border


def _pair_blocks(pb: _Problem, lin: _Linear) -> np.ndarray:
    """The 5×5 block of the reduced matrix of every co-observed star pair.

    Parameters
    ----------
    pb : _Problem
        Its network's pair contributions (t, i, j), sorted by pair, and ``chunk_pairs``.
    lin : _Linear
        The whitened star partials ``At`` [n_t, n_max, 5] (1/rad) and the tiles' orthonormal
        bases ``U`` [n_t, n_max, p].

    Returns
    -------
    ndarray[n_u, 25]
        Σ over the tiles that observed both stars of (δ_ij − U_i·U_j) a_i a_jᵀ, row-major,
        for the pairs ``net.uniq_sa >= net.uniq_sb`` (1/rad², per yr for proper motions).

    Notes
    -----
    The work is done in a transposed layout (components × contributions), in chunks that
    stay in cache: the sums over each pair's contributions are then contiguous for
    ``reduceat``, several times faster than over the rows of a (contributions × 25) array.
    """
    net = pb.net
    n_flat = net.n_t * net.n_max
    a_t = lin.At.reshape(n_flat, 5).T.copy()  # [5, n_t n_max]
    u_t = lin.U.reshape(n_flat, -1).T.copy()  # [p, n_t n_max]
    acc = np.empty((25, len(net.uniq_sa)))
    chunks = _chunks(net.group_starts, len(net.pair_t), pb.chunk_pairs)
    for c0, c1, u0, u1 in tqdm(
        chunks,
        desc="assembly",
        unit="chunk",
        disable=not pb.progress or len(chunks) < 4,
        leave=False,
    ):
        t, i, j = net.pair_t[c0:c1], net.pair_i[c0:c1], net.pair_j[c0:c1]
        fi, fj = t * net.n_max + i, t * net.n_max + j
        q = (i == j) - np.einsum("pn,pn->n", np.take(u_t, fi, axis=1), np.take(u_t, fj, axis=1))
        ai = np.take(a_t, fi, axis=1) * q
        vals = (ai[:, None, :] * np.take(a_t, fj, axis=1)[None, :, :]).reshape(25, -1)
        acc[:, u0:u1] = np.add.reduceat(vals, net.group_starts[u0:u1] - c0, axis=1)
    return acc.T


def _assemble(pb: _Problem, lin: _Linear, timings: dict):
    """The supernodes' column blocks of the reduced matrix, its rhs, the border column of the
    global length, and the pair blocks (:func:`_pair_blocks`) they were scattered from."""
    t0 = time.perf_counter()
    net = pb.net
    b_s, border = _rhs(pb, lin)
    acc = _pair_blocks(pb, lin)
    sn = net.sn
    blocks = [np.zeros((len(ix), n_own)) for ix, n_own in zip(sn.index, sn.sizes(), strict=True)]
    # Only the lower triangle of the diagonal blocks is filled (pairs s_a >= s_b): the
    # factorisation reads no more, so the blocks are not symmetrised.
    for k, u_idx, flat in net.targets:
        blocks[k].reshape(-1)[flat.reshape(-1)] = acc[u_idx].reshape(-1)
    timings["assembly_s"] = timings.get("assembly_s", 0.0) + time.perf_counter() - t0
    return blocks, b_s, border, acc


def _constraints(pb: _Problem, st: _State):
    """Gauge modes of the current update and the rhs of the six no-rotation/spin conditions."""
    p_ap, params, n_s = pb.p_ap, st.params, pb.n_s
    G = gauge_modes(p_ap).reshape(n_s, 5, 6)
    # The constraints are on Δλ cos β_apriori; the unknown is δλ cos β_current.
    G[:, 0, :] *= (pb.cos_ap / np.cos(params[:, 1]))[:, None]
    dl = np.mod(params[:, 0] - p_ap[:, 0] + np.pi, 2.0 * np.pi) - np.pi
    delta = np.stack(
        [
            dl * pb.cos_ap,
            params[:, 1] - p_ap[:, 1],
            params[:, 2] - p_ap[:, 2],
            params[:, 3] - p_ap[:, 3],
            np.zeros(n_s),
        ],
        axis=1,
    )
    current = gauge_modes(p_ap).T @ delta.reshape(-1)
    return G.reshape(pb.n_x, 6), -current


def _factor(pb: _Problem, blocks, GE) -> SupernodalCholesky:
    """Cholesky of the reduced matrix with the gauge patch G_E G_Eᵀ added to the patch's
    diagonal block."""
    net = pb.net
    k = net.patch_node
    GE0 = GE[pb.patch]  # the patch's rows: its supernode's own unknowns
    blocks[k][: len(GE0)] += GE0 @ GE0.T
    try:
        return SupernodalCholesky.factor(net.sn, blocks, overwrite=True)
    except NotPositiveDefiniteError as exc:
        s_bad = exc.index // 5
        raise GridFitError(
            f"the reduced normal matrix is not positive definite at star_id "
            f"{int(pb.star_ids[min(s_bad, pb.n_s - 1)])} ({STAR_COLUMNS[exc.index % 5]}): its "
            "observations do not determine its five parameters"
        ) from None


def _bordered_solve(pb: _Problem, fac, b_s, border, Gs, GE, cs):
    """The star update of the exact, bordered (Lagrange) system; returns (dx, dg, border)."""
    cols = [Gs, GE]
    if pb.has_global:
        cols.insert(0, border["n_sg"][:, None])
    Acol = np.concatenate(cols, axis=1)
    # Bordered (exact Lagrange) solve.  With Z = (N + G_E G_Eᵀ)⁻¹ and the border columns
    # A = [n_sg, G, G_E]: x = Z (b + A v), v = (−δg, −λ, μ) with λ the multipliers and
    # μ = G_Eᵀx; the conditions n_gsᵀx + n_gg δg = b_g, Gᵀx = c and G_Eᵀx = μ give
    # (AᵀZA − E) v = (b_g, c, 0) − AᵀZb with E = diag(n_gg, 0₆, I₆).
    # One solve for the border columns and the right-hand side: the solve is bound by reading
    # the factor, so the extra column is free.
    n_b = Acol.shape[1]
    sol = fac.solve(np.column_stack([Acol, b_s]))
    ZA, Zb = sol[:, :n_b], sol[:, n_b]
    E = np.zeros((n_b, n_b))
    rhs = np.zeros(n_b)
    o = 0
    if pb.has_global:
        E[0, 0] = border["n_gg"]
        rhs[0] = border["b_g"]
        o = 1
    rhs[o : o + 6] = cs
    E[o + 6 :, o + 6 :] = np.eye(6)
    M = Acol.T @ ZA - E
    M = 0.5 * (M + M.T)
    rhs = rhs - Acol.T @ Zb
    # Column-norm equilibration: the six μ rows can have a near-zero diagonal.
    sc = 1.0 / np.sqrt(np.linalg.norm(M, axis=0))
    v = sc * np.linalg.solve(M * sc[:, None] * sc[None, :], rhs * sc)
    dx = Zb + ZA @ v
    dg = -v[0] if pb.has_global else 0.0
    return dx, dg, dict(Acol=Acol, ZA=ZA, M=M, n_b=n_b)


def _step(pb: _Problem, st: _State, lin: _Linear, timings: dict, F: _Factorised | None):
    """One Gauss–Newton step; back-substitute the tile updates.  Returns (step, factorised).

    Without ``F`` the reduced matrix of ``lin`` is assembled and factorised (a full step).
    With ``F`` its factorisation is reused as the matrix and only the right-hand side is new
    (a chord step): the step still solves for the exact gradient of the current state, so
    the iteration has the same fixed point; the matrix only sets how fast it gets there.
    """
    if F is None:
        blocks, b_s, border, pairs = _assemble(pb, lin, timings)
        # The gauge columns' scale: the mean diagonal of N per parameter type (over all stars;
        # it only conditions the bordered system, whose solution does not depend on it).
        d_diag = np.concatenate([np.diagonal(B) for B in blocks]).reshape(-1, 5)
        d_scale = np.sqrt(np.mean(d_diag, axis=0))
        scale_cols = np.array([d_scale[0]] * 3 + [d_scale[2]] * 3)
        G, c = _constraints(pb, st)
        GE = np.where(pb.patch[:, None], G * scale_cols, 0.0)
        t0 = time.perf_counter()
        fac = _factor(pb, blocks, GE)
        del blocks
        timings["factor_s"] = timings.get("factor_s", 0.0) + time.perf_counter() - t0
        F = _Factorised(fac, lin, scale_cols, GE, pb.w_obs, {}, pairs)
    else:
        t0 = time.perf_counter()
        b_s, border = _rhs(pb, lin)
        timings["assembly_s"] = timings.get("assembly_s", 0.0) + time.perf_counter() - t0
        G, c = _constraints(pb, st)
    full = F.lin is lin
    t0 = time.perf_counter()
    Gs = G * F.scale_cols
    dx, dg, border_solution = _bordered_solve(pb, F.fac, b_s, border, Gs, F.GE, c * F.scale_cols)
    if full:
        F.border = border_solution
    # Back-substitution of the tile updates.
    net, n_s = pb.net, pb.n_s
    dxs = dx.reshape(n_s, 5)
    xs_pad = np.concatenate([dxs, np.zeros((1, 5))])[np.append(net.star_obs, n_s)[net.slots]]
    zres = lin.rt - np.einsum("tik,tik->ti", lin.At, xs_pad)
    if pb.has_global:
        zres = zres - lin.gt * dg
    wt = np.einsum("tip,ti->tp", lin.U, zres)
    dy = np.linalg.solve(lin.R, wt[..., None])[..., 0]
    timings["solve_s"] = timings.get("solve_s", 0.0) + time.perf_counter() - t0
    return _Step(dxs, dy, dg, full), F


def _update_sizes(pb: _Problem, st: _State, lin: _Linear, s: _Step) -> tuple[float, dict]:
    """The largest update (µas, µas/yr; tiles as δd/L) and its breakdown by parameter kind."""
    dxs, dy, dg = s.dxs, s.dy, s.dg
    L_now = st.length + st.g_length
    # Tiles count by the largest change they make in any of their modelled delays, as an
    # angle over the baseline (the brief's δC/L generalised): a poorly determined
    # combination of a tile's angles and offset jitters at the float64 floor of the
    # delays (1 ulp of 10 m ≈ 4e-5 µas) times its formal error, far above 1e-3 µas for
    # some tiles, while its effect on the delays — all the stars see — is at that floor.
    dd = np.einsum("tip,tp->ti", lin.Tt, dy)
    if pb.has_global:
        dd = dd + lin.gt / np.append(pb.w_obs, 1.0)[pb.net.slots] * dg
    upd = {
        "star_position": np.abs(dxs[:, :2]).max() / UAS_RAD,
        "star_pm": np.abs(dxs[:, 2:4]).max() / UAS_RAD,
        "star_plx": np.abs(dxs[:, 4]).max() / UAS_RAD,
        "tile_delay": np.abs(dd / L_now[:, None]).max() / UAS_RAD,
    }
    max_upd = float(max(upd.values()))
    upd["tile_angles"] = np.abs(dy[:, :2]).max() / UAS_RAD
    upd["tile_offset"] = np.abs(dy[:, 2] / L_now).max() / UAS_RAD
    if pb.n_tp == 4:
        upd["tile_length"] = np.abs(dy[:, 3] / L_now).max() / UAS_RAD
    if pb.has_global:
        upd["global_length"] = abs(dg) / np.mean(pb.length0) / UAS_RAD
    return max_upd, {k: float(v) for k, v in upd.items()}


def _apply(pb: _Problem, st: _State, s: _Step) -> None:
    """Apply a step: stars, then tile rotations re-expressed about the scheduled axes."""
    x0, y0, z0 = pb.axes0
    st.params = apply_star_update(st.params, s.dxs)
    x, y, z = rotate_axes(x0, y0, z0, st.rot[:, 0], st.rot[:, 1])[:3]
    xn = rotate_axes(x, y, z, s.dy[:, 0], s.dy[:, 1])[0]
    st.rot = np.stack(rotation_angles(xn, x0, y0, z0), axis=1)
    st.offset = st.offset + s.dy[:, 2]
    if pb.n_tp == 4:
        st.length = st.length + s.dy[:, 3]
    st.g_length += s.dg


@dataclass
class _Iterations:
    """What the Gauss–Newton loop leaves for the result (internal)."""

    status: int
    message: str
    iterations: int
    history: list
    breakdown: list
    chi2_hist: list
    F: _Factorised | None  # the last factorisation (formal errors, diagnostics, chord steps)
    kinds: list  # per step: "full" (factorised) or "chord"; "final" for the formal errors


def _iterate(
    pb: _Problem, st: _State, max_iterations, tolerance_uas, timings, F: _Factorised | None = None
) -> _Iterations:
    """Gauss–Newton iterations until the largest update is below the tolerance.

    The first step factorises (unless ``F`` is given); later steps reuse the factorisation as
    chord steps while each shrinks the update by at least :data:`CHORD_CONTRACTION`, and
    factorise again after one that does not.  After the first step from the a-priori point
    the Jacobian changes by ~1e-6 relative, so the chord steps contract by ~1e-6 each: as
    fast as Newton's at a fraction of the cost.
    """
    it = _Iterations(1, f"maximum number of iterations ({max_iterations}) reached", 0, [], [], [],
                     F, [])  # fmt: skip
    bar = tqdm(
        total=max_iterations, desc="gridfit", unit="it", disable=not pb.progress, leave=False
    )
    while it.iterations < max_iterations:
        it.iterations += 1
        t0 = time.perf_counter()
        lin = _linearise(pb, st)
        it.chi2_hist.append(lin.chi2)
        timings["linearise_s"] = timings.get("linearise_s", 0.0) + time.perf_counter() - t0
        step, it.F = _step(pb, st, lin, timings, it.F)
        it.kinds.append("full" if step.full else "chord")
        max_upd, upd = _update_sizes(pb, st, lin, step)
        poor = not step.full and bool(it.history) and max_upd > CHORD_CONTRACTION * it.history[-1]
        it.history.append(max_upd)
        it.breakdown.append(upd)
        _apply(pb, st, step)
        it.F.moved_uas += max_upd
        bar.set_postfix(max_update_uas=f"{max_upd:.3g}", chi2=f"{lin.chi2:.4g}")
        bar.update(1)
        if max_upd < tolerance_uas:
            it.status = 0
            it.message = (
                f"converged: largest update {max_upd:.3g} µas < tolerance {tolerance_uas:g} µas"
            )
            break
        if poor:
            it.F = None  # the chord matrix has drifted too far: factorise at the next step
    bar.close()
    return it


def _finish(
    pb: _Problem, st: _State, it: _Iterations, baseline_length, formal_errors, diagnostics,
    timings, t_start,
) -> GridSolution:  # fmt: skip
    """Final residuals, χ², formal errors and diagnostics: the :class:`GridSolution`."""
    net, n_s, n_t, n_tp, has_global = pb.net, pb.n_s, pb.n_t, pb.n_tp, pb.has_global
    x, y, z, L = _tile_state(pb, st)
    to = net.tile_obs
    trig = observation_trig(st.params, net.star_obs, pb.t_obs, pb.orbit)
    dmod = model_delays(
        st.params[net.star_obs], pb.t_obs, pb.t_ref_s, x[to], L[to], st.offset[to], trig
    )
    resid = pb.delay_obs - dmod
    chi2 = float(np.sum((resid * pb.w_obs) ** 2))
    n_par = 5 * n_s + n_tp * n_t + (1 if has_global else 0)
    dof = pb.n_obs - n_par + 6

    sig_x = np.full((n_s, 5), np.nan)
    sig_t = np.full((n_t, 4), np.nan)
    sig_g = np.nan
    if n_tp == 3:
        sig_t[:, 3] = 0.0
    f_flops, i_flops = net.sn.flops()
    condition: dict = {
        "n_supernodes": len(net.sn.parent),
        "max_supernode_params": int(np.max(net.sn.sizes())),
        "max_front_params": int(max(len(ix) for ix in net.sn.index)),
        "factor_gflop": f_flops / 1e9,
        "selected_inverse_gflop": i_flops / 1e9,
    }
    # No factorisation is kept when neither is asked for and the last step was a poor chord.
    fac, border = (it.F.fac, it.F.border) if it.F is not None else (None, None)
    if formal_errors:
        t0 = time.perf_counter()
        sig_x, sig_t_est, sig_g = _formal_errors(fac, border, it.F.lin, net, n_tp, has_global)
        sig_t[:, :n_tp] = sig_t_est
        if has_global:
            sig_t[:, 3] = sig_g
        timings["formal_errors_s"] = time.perf_counter() - t0
    if diagnostics:
        t0 = time.perf_counter()
        condition.update(_condition(fac, border, it.F.pairs, gauge_modes(st.params), net, pb.n_x))
        timings["diagnostics_s"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_start
    return GridSolution(
        status=it.status,
        success=it.status == 0,
        message=it.message,
        iterations=it.iterations,
        chi2=chi2,
        chi2_reduced=chi2 / dof if dof > 0 else float("nan"),
        dof=int(dof),
        n_observations=int(pb.n_obs),
        n_stars=int(n_s),
        n_tiles=int(n_t),
        max_last_update_uas=it.history[-1],
        update_history_uas=it.history,
        chi2_history=it.chi2_hist,
        condition=condition,
        timings=timings,
        gauge=GAUGE_TEXT.format(n=n_s),
        baseline_length=baseline_length,
        t_ref_s=float(pb.t_ref_s),
        star_id=pb.star_ids,
        params=st.params,
        formal_errors=sig_x,
        star_n_obs=pb.star_n_obs,
        tile_id=pb.tile_ids,
        tile_n_obs=np.bincount(pb.tile_obs, minlength=n_t),
        tile_params=np.column_stack([st.rot, st.offset, st.length + st.g_length]),
        tile_formal_errors=sig_t,
        global_length_m=float(np.mean(pb.length0) + st.g_length) if has_global else float("nan"),
        global_length_sigma_m=float(sig_g),
        obs_id=pb.d["obs_id"].to_numpy(),
        residuals_m=resid,
        excluded_tiles=pb.small,
        n_obs_flagged=pb.n_flagged,
        extra={"update_breakdown_uas": it.breakdown, "steps": it.kinds},
    )


def _model_rows(params, pb: _Problem, x, y, z, L, offset):
    """Model and partials for every observation (tile state gathered per observation; the
    stars' cosines and sines once per star, the orbit's from ``pb``)."""
    net = pb.net
    to = net.tile_obs
    trig = observation_trig(params, net.star_obs, pb.t_obs, pb.orbit)
    return model_and_partials(
        params[net.star_obs], pb.t_obs, pb.t_ref_s, x[to], y[to], z[to], L[to], offset[to], trig
    )


def _formal_errors(fac, bs, lin: _Linear, net: _Network, n_tp: int, has_global: bool):
    """Formal errors of the stars, the tiles and the global length.

    The constrained covariance of the star updates is C = Z − Z A M⁻¹ Aᵀ Z (Z the inverse of
    the factorised matrix, A the border columns); tile covariances are
    (TᵀT)⁻¹ + H C Hᵀ with H = R⁻¹Uᵀ Ã_t, evaluated through the scalars a_iᵀ C_{s_i s_j} a_j
    of the star pairs inside each tile.
    """
    n_s = net.n_s
    ZA, M = bs["ZA"], bs["M"]
    Minv = np.linalg.inv(M)
    Z = fac.selected_inverse()
    zdiag = np.concatenate([np.diagonal(B) for B in Z])
    low = np.einsum("ij,jk,ik->i", ZA, Minv, ZA)
    var_x = zdiag - low
    sig_x = np.sqrt(np.maximum(var_x, 0.0)).reshape(n_s, 5)
    var_g = -Minv[0, 0] if has_global else np.nan
    cov_xg = (ZA @ Minv[:, 0]).reshape(n_s, 5) if has_global else None

    # Covariance blocks of the co-observed star pairs.
    n_u = len(net.uniq_sa)
    Cu = np.empty((n_u, 25))
    for k, u_idx, flat in net.targets:
        Cu[u_idx] = Z[k].reshape(-1)[flat.reshape(-1)].reshape(-1, 25)
    del Z
    ZA5 = ZA.reshape(n_s, 5, -1)
    for u0 in range(0, n_u, 200_000):
        sl = slice(u0, u0 + 200_000)
        left = np.einsum("uim,mn->uin", ZA5[net.uniq_sa[sl]], Minv)
        Cu[sl] -= np.einsum("uin,ujn->uij", left, ZA5[net.uniq_sb[sl]]).reshape(-1, 25)

    Rinv = np.linalg.inv(lin.R)
    var_t = np.sum(Rinv**2, axis=2)  # diag((TᵀT)⁻¹)
    V = np.einsum("tpq,tiq->tpi", Rinv, lin.U)  # R⁻¹Uᵀ, [n_t, p, n_max]
    var_t[:, :n_tp] += _tile_pair_sums(Cu, V, lin, net, n_tp)
    if has_global:
        hg = np.einsum("tpi,ti->tp", V, lin.gt)
        valid = net.slots < len(net.star_obs)
        s_slot = np.where(valid, np.append(net.star_obs, 0)[net.slots], 0)
        ac = np.einsum("tik,tik->ti", lin.At, cov_xg[s_slot]) * valid
        cross = np.einsum("tpi,ti->tp", V, ac)
        var_t[:, :n_tp] += 2.0 * cross * hg + hg**2 * var_g
    sig_t = np.sqrt(np.maximum(var_t, 0.0))
    return sig_x, sig_t, float(np.sqrt(var_g)) if has_global else float("nan")


def _tile_pair_sums(Cu: np.ndarray, V: np.ndarray, lin: _Linear, net: _Network, n_tp: int):
    """Σ_ij V_pi V_pj a_iᵀ C_{s_i s_j} a_j per tile and tile parameter, ``[n_t, n_tp]``.

    Parameters
    ----------
    Cu : ndarray[n_u, 25]
        Constrained covariance block of every co-observed star pair (rad², row-major 5×5).
    V : ndarray[n_t, n_tp, n_max]
        R⁻¹Uᵀ of each tile.
    lin : _Linear
        Its whitened star partials ``At``.
    net : _Network
        The pair contributions (t, i, j), sorted by pair.

    Notes
    -----
    In the transposed layout (components × contributions) of :func:`_pair_blocks`, in
    cache-sized chunks, as a_iᵀ (C a_j): two small contractions over contiguous rows, not a
    three-operand einsum over a (contributions × 25) gather.
    """
    n_flat = net.n_t * net.n_max
    a_t = lin.At.reshape(n_flat, 5).T.copy()  # [5, n_t n_max]
    v_t = V.transpose(1, 0, 2).reshape(n_tp, n_flat)  # [p, n_t n_max]
    c_t = Cu.T.copy()  # [25, n_u]
    out = np.zeros((net.n_t, n_tp))
    size = 50_000
    for c0 in range(0, len(net.pair_t), size):
        t, i, j = net.pair_t[c0 : c0 + size], net.pair_i[c0 : c0 + size], net.pair_j[c0 : c0 + size]
        fi, fj = t * net.n_max + i, t * net.n_max + j
        cu = np.take(c_t, net.pair_uid[c0 : c0 + size], axis=1).reshape(5, 5, -1)  # C_{s_i s_j}
        y = np.einsum("kln,ln->kn", cu, np.take(a_t, fj, axis=1))  # C a_j
        cij = np.einsum("kn,kn->n", np.take(a_t, fi, axis=1), y)
        # The contributions are the slot pairs with s_i >= s_j: a pair of two stars stands
        # for both of its orders (×2); slot pairs of one star are listed in both orders
        # already (a tile may observe a star twice), so they count once.  By star, not by
        # slot: by slot, a star observed twice in a tile had its cross terms counted twice.
        uid = net.pair_uid[c0 : c0 + size]
        cij *= np.where(net.uniq_sa[uid] == net.uniq_sb[uid], 1.0, 2.0)
        vi, vj = np.take(v_t, fi, axis=1), np.take(v_t, fj, axis=1)
        for p in range(n_tp):
            out[:, p] += np.bincount(t, cij * vi[p] * vj[p], minlength=net.n_t)
    return out


def _condition(fac, bs, pairs: np.ndarray, G: np.ndarray, net: _Network, n_x: int) -> dict:
    """Condition estimate of the constrained star system and gauge-mode Rayleigh quotients.

    Products with N use the sparse matrix of the co-observed pairs' 5×5 blocks (~2 million
    numbers at the nominal scale), not the factor (~12 million): each costs a tenth of
    the memory traffic.  Products with the constrained inverse solve with the factor.
    """
    from scipy.sparse.linalg import LinearOperator, eigsh

    ZA, M = bs["ZA"], bs["M"]
    Minv = np.linalg.inv(M)
    N = _sparse_normal(pairs, net)

    def c_mul(v):
        return fac.solve(v) - ZA @ (Minv @ (ZA.T @ v))

    # Jacobi scaling by the diagonal of N.
    s = 1.0 / np.sqrt(N.diagonal())
    opN = LinearOperator((n_x, n_x), matvec=lambda v: s * (N @ (s * v)), dtype=np.float64)
    opC = LinearOperator((n_x, n_x), matvec=lambda v: c_mul(v / s) / s, dtype=np.float64)
    lam_max = float(eigsh(opN, k=1, which="LA", tol=1e-3, return_eigenvectors=False)[0])
    inv_min = float(eigsh(opC, k=1, which="LA", tol=1e-3, return_eigenvectors=False)[0])
    Gs = G / s[:, None]  # in the scaled variables
    Gs /= np.linalg.norm(Gs, axis=0)
    rq = [float(g @ (s * (N @ (s * g)))) / lam_max for g in Gs.T]
    return {
        "condition_number": lam_max * inv_min,
        "lambda_max_scaled": lam_max,
        "lambda_min_constrained_scaled": 1.0 / inv_min,
        "gauge_rayleigh_over_lambda_max": rq,
    }


def _sparse_normal(pairs: np.ndarray, net: _Network):
    """The reduced star matrix N as a sparse CSR matrix ``[5 n_s, 5 n_s]``.

    Parameters
    ----------
    pairs : ndarray[n_u, 25]
        The 5×5 block of every co-observed star pair (s_a ≥ s_b), row-major.
    net : _Network
        Its ``uniq_sa``, ``uniq_sb`` name the pairs.
    """
    from scipy.sparse import csr_matrix

    comps = np.arange(5)
    sa, sb = net.uniq_sa, net.uniq_sb
    rows = (5 * sa[:, None, None] + comps[None, :, None]) + 0 * comps[None, None, :]
    cols = (5 * sb[:, None, None] + comps[None, None, :]) + 0 * comps[None, :, None]
    off = sa != sb  # the blocks above the diagonal are the transposes of those below
    r = np.concatenate([rows.reshape(-1), cols[off].reshape(-1)])
    c = np.concatenate([cols.reshape(-1), rows[off].reshape(-1)])
    v = np.concatenate([pairs.reshape(-1), pairs[off].reshape(-1)])
    n = 5 * net.n_s
    return csr_matrix((v, (r, c)), shape=(n, n))
