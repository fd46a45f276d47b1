"""model §15.4, what sets the knee of the catalog-error law (``simsim study knee``).

In: a resolved configuration (its scale and surrogate step), a seed and the options below.
Out, in the output directory: ``results.parquet`` / ``results.csv`` (one row per grid fit),
``knee.csv`` (one row per case: the realised RMS of the error per unit σ_u, the fraction of its
variance the tile parameters absorb, the RMS left, the predicted and the measured σ_k with its
error, σ_k per unit realised RMS), ``summary.json``, ``knee.png`` and the working folders
``schedule/``, ``sim/``, ``errors/`` (each case's error per unit σ_u, one ``.npy`` per seed)
and ``sweep/`` (the runner's grid fits, resumable).

Method.  The field-dependent error is a constant per observation added to the science
delay-line metrology, so it adds to the reported delays exactly (model §15.1; tested against
direct runs in tests/studies/test_studies.py).  Each seed is simulated once with σ_u = 0, and
every case adds σ_u · e_case to ``delay_m`` before its grid fit.  The cases (:func:`knee_cases`):

- ``field`` errors: correlation length ℓ ∈ {0, 0.01, 0.03, 0.1, 0.3, 1, 3} FoR radii; ℓ = 0 is
  a fresh independent draw per observation; otherwise the field is drawn once per mission (the
  field of model §15.1 for ℓ = 0.1, :class:`fullsim.whpert.RandomField`) or redrawn per tile;
  amplitude laws ``gauss`` (zero mean, unit RMS over the FoR), ``uniform_sym`` (uniform on
  [−1, 1]) and ``uniform_pos`` (uniform on [0, 1), nothing subtracted);
- ``cubic`` errors δφ³ + δθ³ with the offsets in FoR radii, in FoR full widths, or in degrees.

For each case, :func:`tile_projection` fits the grid fit's tile model (an offset and the two
baseline rotations of model §13) to e_case tile by tile, giving the part absorbed and the part
left; the predicted knee is σ_k = σ_d0 / rms_left, with σ_d0 the RMS of the σ_u = 0 delay
errors after the same projection: the σ_u at which the error left adds as much variance as the
delay noise, if it acted on the catalog like that noise.  The measured σ_k comes from three σ_u
points per case (``sigma_u_over_predicted`` times the prediction) and one σ_u = 0 fit per seed,
fitted jointly with σ₀ shared (:func:`fit_knee`).

Options (``[study]`` table):

- ``cases`` ("all"): a list of case names (:func:`knee_cases`) to run a subset.
- ``sigma_u_over_predicted`` ([1, 3, 10]): the σ_u points of each case, in units of its
  predicted σ_k.
- ``seeds`` (1) simulator seeds ``seed, seed + 1, ...`` for every case; ``anchor_seeds`` (3):
  seeds for the two anchor cases (the model §15.1 definitions: ``field-mission-gauss-l0.1`` and
  ``cubic-radius``), whose seed-to-seed scatter of σ_k is reported.
- ``fidelity`` ("fast"), ``batch`` (default :func:`studies.mission.default_batch`), ``device``
  ("cpu"), ``overwrite`` (false).
- ``delays`` ([]): existing σ_u = 0 delay files, one per seed in order, with ``schedule`` (the
  schedule folder they were made from): the simulations are then read instead of run (their
  provenance is checked against the schedule and the seed).

Choices where model §15.4 leaves room (docs/model/15_studies.md): the per-tile fields use 64
random Fourier features normalised exactly over the disk (per-mission fields: 512 features on a
401² grid); the uniform laws map the Gaussian field through its own empirical
distribution over the FoR (so they are exactly uniform over the FoR, with the field's spatial
correlation); the prediction ignores the correlation of the error left between observations.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from fullsim.mission.config import Config, config_from_dict, dump_config
from fullsim.mission.rng import stream
from fullsim.whpert import RandomField, uncalibrated_error_m
from studies.common import (
    check_options,
    ensure_schedule,
    json_clean,
    write_resolved_config,
    write_results,
    write_summary,
)
from studies.runner import TaskSpec, collect, run_tasks, sha256_file
from studies.tiles import delay_chi2_after_tiles, tile_projection

__all__ = [
    "DEFAULTS", "knee_cases", "unit_error", "tile_projection", "delay_chi2_after_tiles",
    "fit_knee", "run_knee",
]  # fmt: skip

ELLS = (0.0, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0)
ANCHORS = ("field-mission-gauss-l0.1", "cubic-radius")
DEFAULTS: dict[str, Any] = {
    "cases": "all",
    "sigma_u_over_predicted": [1.0, 3.0, 10.0],
    "seeds": 1,
    "anchor_seeds": 3,
    "fidelity": "fast",
    "batch": None,
    "device": "cpu",
    "overwrite": False,
    "delays": [],
    "schedule": "",
}
_TILE_FEATURES = 64
_TILE_POINTS = 2000


def knee_cases() -> list[dict[str, Any]]:
    """The model §15.4 family: one dict per case (``name``, ``kind``, ``ell``, ``draw``, ``amp``,
    ``norm``).  ℓ = 0 is one case per amplitude law (a draw per observation: the draw rule does
    not apply)."""
    cases = []

    def field(ell, draw, amp):
        name = f"field-obs-{amp}" if ell == 0 else f"field-{draw}-{amp}-l{ell:g}"
        return {"name": name, "kind": "field", "ell": ell, "draw": "obs" if ell == 0 else draw,
                "amp": amp, "norm": ""}  # fmt: skip

    cases.append(field(0.0, "obs", "gauss"))
    for draw in ("mission", "tile"):
        cases += [field(ell, draw, "gauss") for ell in ELLS[1:]]
    for amp in ("uniform_sym", "uniform_pos"):
        cases.append(field(0.0, "obs", amp))
        cases += [field(0.1, draw, amp) for draw in ("mission", "tile")]
    for norm in ("radius", "width", "degrees"):
        cases.append({"name": f"cubic-{norm}", "kind": "cubic", "ell": float("nan"), "draw": "",
                      "amp": "", "norm": norm})  # fmt: skip
    return cases


def _fibonacci_disk(n: int) -> np.ndarray:
    """n points spread evenly over the unit disk (sunflower pattern), [n, 2]."""
    k = np.arange(n) + 0.5
    r = np.sqrt(k / n)
    a = np.pi * (3.0 - math.sqrt(5.0)) * k
    return np.column_stack([r * np.cos(a), r * np.sin(a)])


def _disk_moments(omega: np.ndarray, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact mean and RMS about the mean over the unit disk of Σ_k cos(ω_k·x + φ_k).

    The disk average of exp(iω·x) is J(ω) = 2 J₁(|ω|)/|ω| (real: the disk is symmetric), so
    the mean is Σ cos φ_k J(ω_k) and the mean square Σ_jk ½[cos(φ_j − φ_k) J(ω_j − ω_k) +
    cos(φ_j + φ_k) J(ω_j + ω_k)].  ``omega`` [T, K, 2], ``phi`` [T, K]; returns two [T].
    """
    from scipy.special import j1

    def jdisk(w):
        r = np.linalg.norm(w, axis=-1)
        safe = np.where(r > 1e-12, r, 1.0)
        return np.where(r > 1e-12, 2.0 * j1(safe) / safe, 1.0)

    mean = np.sum(np.cos(phi) * jdisk(omega), axis=-1)
    dm = jdisk(omega[:, :, None, :] - omega[:, None, :, :])
    dp = jdisk(omega[:, :, None, :] + omega[:, None, :, :])
    msq = 0.5 * np.sum(
        np.cos(phi[:, :, None] - phi[:, None, :]) * dm
        + np.cos(phi[:, :, None] + phi[:, None, :]) * dp,
        axis=(1, 2),
    )
    return mean, np.sqrt(np.maximum(msq - mean**2, 0.0))


def _tile_fields(seed, ell, amp, tile_of_obs, az, el, n_tiles) -> np.ndarray:
    """A field redrawn per tile at each observation, normalised over the disk of each tile.

    Zero mean and unit RMS over the disk exactly (:func:`_disk_moments`); the uniform laws map
    it through its distribution over the disk, estimated on 2000 Fibonacci points.
    """
    g = stream(seed, "knee.tile_field", int(round(ell * 1e6)))
    omega = g.normal(0.0, 1.0 / ell, (n_tiles, _TILE_FEATURES, 2))
    phi = g.uniform(0.0, 2.0 * np.pi, (n_tiles, _TILE_FEATURES))
    pts = _fibonacci_disk(_TILE_POINTS)
    out = np.empty(len(az))
    order = np.argsort(tile_of_obs, kind="stable")
    bounds = np.searchsorted(tile_of_obs[order], np.arange(n_tiles + 1))
    for a in range(0, n_tiles, 100):
        b = min(a + 100, n_tiles)
        mean, rms = _disk_moments(omega[a:b], phi[a:b])
        if amp != "gauss":
            raw_p = np.cos(np.einsum("pk,tjk->tpj", pts, omega[a:b]) + phi[a:b, None, :]).sum(-1)
        for t in range(a, b):
            sel = order[bounds[t] : bounds[t + 1]]
            if len(sel) == 0:
                continue
            x = np.column_stack([az[sel], el[sel]])
            raw = np.cos(x @ omega[t].T + phi[t]).sum(-1)
            if amp == "gauss":
                out[sel] = (raw - mean[t - a]) / rms[t - a]
            else:
                ref = np.sort(raw_p[t - a])
                out[sel] = _amplitude(amp, np.searchsorted(ref, raw) / len(ref))
    return out


def _amplitude(amp: str, u: np.ndarray) -> np.ndarray:
    """A uniform [0, 1) variable mapped to the amplitude law (``uniform_sym``/``uniform_pos``)."""
    return 2.0 * u - 1.0 if amp == "uniform_sym" else u


def unit_error(case: dict, cfg: Config, seed: int, obs_true: pd.DataFrame) -> np.ndarray:
    """The case's error at every scheduled observation per unit σ_u (dimensionless, [N]).

    Parameters
    ----------
    case : dict
        One of :func:`knee_cases`.
    cfg : Config
        The configuration (FoR radius for the cubic in degrees; ℓ = 0.1 anchor field).
    seed : int
        Simulator seed: the field is drawn from it, as in model §15.1.
    obs_true : DataFrame
        The true schedule (``obs_id``, ``tile_id``, ``offset_az``, ``offset_el``).
    """
    az = obs_true["offset_az"].to_numpy(np.float64)
    el = obs_true["offset_el"].to_numpy(np.float64)
    if case["kind"] == "cubic":
        scale = {"radius": 1.0, "width": 0.5, "degrees": cfg.schedule.for_radius_deg}[case["norm"]]
        return (scale * az) ** 3 + (scale * el) ** 3
    amp, ell = case["amp"], float(case["ell"])
    if case["draw"] == "obs":
        g = stream(seed, "knee.obs_draw", {"gauss": 0, "uniform_sym": 1, "uniform_pos": 2}[amp])
        n = int(obs_true["obs_id"].max()) + 1  # keyed by obs_id: a subset draws the same values
        v = g.normal(0.0, 1.0, n) if amp == "gauss" else _amplitude(amp, g.uniform(0.0, 1.0, n))
        return v[obs_true["obs_id"].to_numpy()]
    if case["draw"] == "tile":
        tiles = obs_true["tile_id"].to_numpy()
        return _tile_fields(seed, ell, amp, tiles, az, el, int(tiles.max()) + 1)
    if amp == "gauss":
        # The model §15.1 field itself (same stream and normalisation as uncalibrated-delay).
        c = cfg.with_overrides(
            errors={"uncalibrated_form": "random", "uncalibrated_sigma_m": 1.0,
                    "uncalibrated_corr_length": ell}
        )  # fmt: skip
        return uncalibrated_error_m(c, seed, az, el)
    field = RandomField(seed, ell)
    n = 201
    x, y = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
    inside = x * x + y * y <= 1.0
    ref = np.sort(field(x[inside], y[inside]))
    return _amplitude(amp, np.searchsorted(ref, field(az, el)) / len(ref))


def _law(s, s0, sk):
    return s0 * np.sqrt(1.0 + (s / sk) ** 2)


def fit_knee(points: pd.DataFrame) -> dict[str, Any]:
    """Joint weighted fit of σ_cat = σ₀ √(1 + (σ_u/σ_k,case)²), σ₀ shared, one σ_k per case.

    Parameters
    ----------
    points : DataFrame
        ``case`` (``"none"`` for σ_u = 0), ``sigma_u`` (case units), ``err_pos_uas`` and its
        data error ``err_pos_se_uas``.

    Returns
    -------
    dict
        ``sigma0_uas``, ``sigma0_err_uas``, ``sigma_k`` and ``sigma_k_err`` (per case, in the
        case's σ_u units), ``chi2``, ``dof``, ``errors_scaled_by_chi2``.  The errors are from the
        Jacobian at the optimum (absolute data errors), scaled by √(χ²/dof) when that exceeds 1.
    """
    from scipy.optimize import least_squares

    cases = sorted(set(points["case"]) - {"none"})
    idx = points["case"].map({c: k for k, c in enumerate(cases)}).fillna(-1).astype(int).to_numpy()
    s = points["sigma_u"].to_numpy(np.float64)
    y = points["err_pos_uas"].to_numpy(np.float64)
    e = points["err_pos_se_uas"].to_numpy(np.float64)
    s0 = float(np.mean(y[idx < 0]))
    # Start: each case's σ_k from its largest point's excess (log σ_k keeps it positive).
    lk0 = []
    for k in range(len(cases)):
        m = idx == k
        j = np.argmax(s[m])
        ratio = max(y[m][j] / s0, 1.0 + 1e-3)
        lk0.append(math.log(s[m][j] / math.sqrt(ratio**2 - 1.0)))

    def resid(p):
        sk = np.exp(np.asarray(p[1:]))[np.maximum(idx, 0)]
        model = np.where(idx < 0, p[0], _law(s, p[0], sk))
        return (y - model) / e

    fit = least_squares(resid, np.array([s0] + lk0), method="lm", xtol=1e-12)
    chi2 = float(np.sum(fit.fun**2))
    dof = len(y) - len(fit.x)
    cov = np.linalg.pinv(fit.jac.T @ fit.jac)
    scale = chi2 / dof if dof > 0 and chi2 > dof else 1.0
    cov *= scale
    sk = np.exp(fit.x[1:])
    return {
        "sigma0_uas": float(fit.x[0]),
        "sigma0_err_uas": float(math.sqrt(cov[0, 0])),
        "sigma_k": dict(zip(cases, sk.tolist(), strict=True)),
        "sigma_k_err": dict(zip(cases, (sk * np.sqrt(np.diag(cov)[1:])).tolist(), strict=True)),
        "chi2": chi2,
        "dof": dof,
        "errors_scaled_by_chi2": bool(scale > 1.0),
    }


def knee_point_task(task: TaskSpec) -> pd.DataFrame:
    """Runner task: add σ_u · e_case to a σ_u = 0 delay file, grid fit, score (one row)."""
    from fullsim.mission.io import read_parquet
    from fullsim.mission.schedule import read_schedule
    from gridfit import solve
    from gridfit.score import catalog_table

    p = task.params
    cfg = config_from_dict(json.loads(p["config_json"]))
    for path, sha in ((p["delays_path"], p["delays_sha256"]), (p["error_path"], p["error_sha256"])):
        if path and sha256_file(Path(path)) != sha:
            raise RuntimeError(f"{path}: changed since the sweep was planned; rerun the study")
    sched = read_schedule(p["schedule_dir"])
    delays = read_parquet(p["delays_path"])
    if p["error_path"]:
        unit = np.load(p["error_path"])
        pos = pd.Index(sched["obs_true"]["obs_id"].to_numpy()).get_indexer(delays["obs_id"])
        delays["delay_m"] = delays["delay_m"].to_numpy() + float(p["sigma_u_m"]) * unit[pos]
    t0 = time.perf_counter()
    zero = not p["error_path"]
    g = cfg.gridfit
    args = (delays, sched["catalog_apriori"], float(sched["meta"]["t_ref_s"]), sched["obs_apriori"])
    kw = dict(baseline_length=g.baseline_length, tolerance_uas=g.tolerance_uas,
              max_iterations=g.max_iterations, diagnostics=False)  # fmt: skip
    # Every point of the law is fitted with weights 1/σ² (all points alike: with the grid's
    # equal magnitudes an excess noise would change the weights by a common factor only, and
    # the estimates not at all); the σ_u = 0 point is also fitted with the excess noise, for
    # the honest formal errors it reports.
    sol = solve(*args, excess_noise=False, formal_errors=zero, **kw)
    if not sol.success:
        raise RuntimeError(f"grid fit of {p['label']} did not converge: {sol.message}")
    _, sc = catalog_table(sol, sched["catalog_true"], sched["catalog_apriori"])
    row = {
        **{k: p[k] for k in ("label", "case", "seed", "sigma_u_m")},
        "err_pos_uas": sc["err_pos_uas"],
        "err_lon_uas": sc["err_lon_uas"],
        "err_lat_uas": sc["err_lat_uas"],
        "err_plx_uas": sc["err_plx_uas"],
        "err_pos_se_uas": sc["err_pos_uas"] / math.sqrt(2.0 * sol.n_stars),
        "chi2_reduced_formal": sol.chi2_reduced,
        "actual_over_formal_pos_no_excess": sc.get("actual_over_formal_pos", float("nan")),
        "n_stars": sol.n_stars,
        "n_observations": sol.n_observations,
        # Filled for the σ_u = 0 point (every part holds the same columns).
        "excess_noise_nm": float("nan"),
        "actual_over_formal_pos": float("nan"),
        "err_pos_uas_with_excess": float("nan"),
        **{
            f"delay_err_{m}_{k}": float("nan")
            for m in ("grid", "tile")
            for k in ("rms_nm", "chi2_reduced", "chi2_reduced_eff", "chi2_se")
        },  # fmt: skip
    }
    if zero and g.excess_noise:
        sol_e = solve(*args, excess_noise=True, formal_errors=True, **kw)
        _, sc_e = catalog_table(sol_e, sched["catalog_true"], sched["catalog_apriori"])
        row.update(
            excess_noise_nm=sol_e.excess_noise_m * 1e9,
            actual_over_formal_pos=sc_e["actual_over_formal_pos"],
            err_pos_uas_with_excess=sc_e["err_pos_uas"],
            **delay_chi2_after_tiles(delays, sched["obs_true"], sol_e.excess_noise_m),
        )
    row["fit_s"] = time.perf_counter() - t0
    return pd.DataFrame([row])


def _validate(options: dict[str, Any]) -> dict[str, Any]:
    o = check_options("knee", options, DEFAULTS)
    names = [c["name"] for c in knee_cases()]
    if o["cases"] == "all":
        o["cases"] = names
    cases = o["cases"]
    if not isinstance(cases, list) or not cases or any(c not in names for c in cases):
        raise ValueError(f"study option cases = {cases!r}: 'all' or a list among {names}")
    f = o["sigma_u_over_predicted"]
    if not (isinstance(f, list) and len(f) >= 1 and all(isinstance(v, (int, float)) and v > 0
                                                        for v in f)):  # fmt: skip
        raise ValueError(f"study option sigma_u_over_predicted = {f!r}: a list of numbers > 0")
    for key in ("seeds", "anchor_seeds"):
        if not (isinstance(o[key], int) and 1 <= o[key] <= 100):
            raise ValueError(f"study option {key} = {o[key]!r}: an integer from 1 to 100")
    if o["fidelity"] not in ("fast", "full"):
        raise ValueError(f"study option fidelity = {o['fidelity']!r}: 'fast' or 'full'")
    if not (o["batch"] is None or (isinstance(o["batch"], int) and o["batch"] >= 1)):
        raise ValueError(f"study option batch = {o['batch']!r}: a positive integer")
    if not isinstance(o["delays"], list) or (o["delays"] and not o["schedule"]):
        raise ValueError("study option delays: a list of delay files, given with schedule")
    return o


def _seed_inputs(cfg, out, seed, o, common) -> tuple[Path, dict, list[tuple[int, Path]]]:
    """The schedule and the σ_u = 0 delay file of every seed (read or simulated)."""
    from studies.mission import run_mission

    n = max(o["seeds"], o["anchor_seeds"])
    if o["delays"]:
        return _given_inputs(o, n)
    sdir, ssum = ensure_schedule(cfg, seed, out / "schedule")
    runs = []
    for k in range(n):
        run_dir = out / "sim" / f"{o['fidelity']}-seed{seed + k}"
        run_mission(
            cfg.with_overrides(errors={"uncalibrated_form": "none", "uncalibrated_sigma_m": 0.0}),
            seed + k, o["fidelity"], sdir, run_dir, batch=o["batch"], device=o["device"],
            overwrite=o["overwrite"], **common,
        )  # fmt: skip
        runs.append((seed + k, run_dir / "delays.parquet"))
    return sdir, ssum, runs


def _given_inputs(o: dict, n: int) -> tuple[Path, dict, list[tuple[int, Path]]]:
    """The ``schedule`` and ``delays`` options, checked: each file made from that schedule,
    without the uncalibrated error, its seed from its provenance."""
    import tomllib

    from fullsim.mission.delayfile import validate_against_schedule
    from fullsim.mission.io import read_parquet, read_provenance
    from fullsim.mission.schedule import read_schedule, schedule_digest

    sdir = Path(o["schedule"])
    if not (sdir / "summary.json").is_file():
        raise ValueError(f"study option schedule = {str(sdir)!r}: not a schedule directory")
    ssum = json.loads((sdir / "summary.json").read_text())
    digest, obs = schedule_digest(sdir), read_schedule(sdir)["obs_apriori"]
    runs = []
    for path in o["delays"][:n]:
        meta = read_provenance(path)
        errors = tomllib.loads(meta.get("config_toml") or "").get("errors", {})
        if errors.get("uncalibrated_form", "none") != "none" and errors.get(
            "uncalibrated_sigma_m", 0.0
        ):
            raise ValueError(f"{path}: simulated with an uncalibrated error; σ_u = 0 is needed")
        validate_against_schedule(read_parquet(path), obs, meta, digest)
        runs.append((int(meta["seed"]), Path(path)))
    return sdir, ssum, runs


def _case_stats(cfg, out, sched, runs, o) -> tuple[list[dict], list[TaskSpec]]:
    """Each (case, seed): its error file, realised and left RMS, prediction, and grid-fit tasks."""
    from fullsim.mission.io import read_parquet

    obs = sched["obs_true"]
    by_name = {c["name"]: c for c in knee_cases()}
    cfg_json = json.dumps(cfg.model_dump(mode="json"), sort_keys=True)
    stats, tasks = [], []
    (out / "errors").mkdir(parents=True, exist_ok=True)
    for k, (s, path) in enumerate(runs):
        d = read_parquet(path)
        d = d[d["flags"] == 0]
        pos = pd.Index(obs["obs_id"].to_numpy()).get_indexer(d["obs_id"].to_numpy())
        o_rows, sig, tid = obs.iloc[pos], d["sigma_m"].to_numpy(), d["tile_id"].to_numpy()
        r0 = tile_projection((d["delay_m"] - d["true_delay_m"]).to_numpy(), sig, tid, o_rows)
        sigma_d0 = float(np.sqrt(np.nanmean(r0**2)))
        base = dict(schedule_dir=str(o["schedule"] or out / "schedule"), config_json=cfg_json,
                    delays_path=str(path), delays_sha256=sha256_file(path), seed=s)  # fmt: skip
        tasks.append(
            TaskSpec(
                len(tasks),
                "knee.point",
                {
                    **base,
                    "label": f"none-seed{s}",
                    "case": "none",
                    "sigma_u_m": 0.0,
                    "error_path": "",
                    "error_sha256": "",
                },
            )
        )
        for name in o["cases"]:
            if k >= o["seeds"] and name not in ANCHORS:
                continue
            e_all = unit_error(by_name[name], cfg, s, obs)
            epath = out / "errors" / f"{name}-seed{s}.npy"
            np.save(epath, e_all)
            e = e_all[pos]
            left = tile_projection(e, sig, tid, o_rows)
            rms, rms_left = float(np.sqrt(np.mean(e**2))), float(np.sqrt(np.nanmean(left**2)))
            pred = sigma_d0 / rms_left
            stats.append({"case": name, "seed": s, "rms_per_sigma_u": rms,
                          "rms_left_per_sigma_u": rms_left,
                          "absorbed_fraction": 1.0 - rms_left**2 / rms**2,
                          "sigma_d0_pm": sigma_d0 * 1e12, "predicted_sigma_k_m": pred})  # fmt: skip
            for f in o["sigma_u_over_predicted"]:
                tasks.append(TaskSpec(len(tasks), "knee.point", {
                    **base, "label": f"{name}-x{f:g}-seed{s}", "case": name,
                    "sigma_u_m": float(f * pred), "error_path": str(epath),
                    "error_sha256": sha256_file(epath)}))  # fmt: skip
    return stats, tasks


def run_knee(
    cfg: Config,
    out_dir: str | Path,
    seed: int,
    scheduler: Any = None,
    n_workers: int | None = None,
    progress: bool = True,
    **options: Any,
) -> dict[str, Any]:
    """Run the model §15.4 study; see the module docstring for the options and outputs.

    Parameters and return as :func:`studies.registry.run_study` (``scheduler`` None: one
    embedded loopback cluster serves the simulations and the grid fits).
    """
    from studies.runner import open_client

    o = _validate(options)
    if scheduler is None and n_workers != 0:
        with open_client(None, n_workers=n_workers, scratch_dir=out_dir) as (client, _, _):
            return _run_knee(cfg, out_dir, seed, dict(scheduler=client, progress=progress), o)
    return _run_knee(
        cfg, out_dir, seed, dict(scheduler=scheduler, n_workers=n_workers, progress=progress), o
    )


def _run_knee(cfg: Config, out_dir, seed: int, common: dict, o: dict) -> dict[str, Any]:
    """The study's body: inputs, error files, grid fits, table, plot and summary."""
    from fullsim.mission.io import MODEL_VERSION
    from fullsim.mission.schedule import read_schedule

    t0 = time.perf_counter()
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    files = {"config.toml": write_resolved_config(out, cfg)}
    sdir, ssum, runs = _seed_inputs(cfg, out, seed, o, common)
    o["schedule"] = str(sdir)
    t_sim = time.perf_counter() - t0
    stats, tasks = _case_stats(cfg, out, read_schedule(sdir), runs, o)
    fp = {"study": "knee", "seed": int(seed), "model_version": MODEL_VERSION}
    res = run_tasks(
        out / "sweep", tasks, knee_point_task, fingerprint=fp, config_text=dump_config(cfg),
        overwrite=o["overwrite"], desc="knee grid fits", **common,
    )  # fmt: skip
    rows = collect(out / "sweep")
    table, fits = _knee_table(rows, pd.DataFrame(stats), o)
    files.update(write_results(out, rows, cfg, seed, "study.knee"))
    files.update(write_results(out, table, cfg, seed, "study.knee", name="knee"))
    files["knee.png"] = str(plot_knee(out / "knee.png", table))
    summary = {
        "study": "knee",
        "seed": seed,
        "seeds": [s for s, _ in runs],
        "law": "sigma_catalog = sigma0 * sqrt(1 + (sigma_u / sigma_k)^2), sigma0 shared",
        "sigma0_uas": fits[str(runs[0][0])]["sigma0_uas"],
        "sigma0_err_uas": fits[str(runs[0][0])]["sigma0_err_uas"],
        "fits": fits,
        "cases": table.to_dict(orient="records"),
        "options": o,
        "scale": {"n_observations": ssum.get("n_observations"), "n_grid": cfg.sky.n_grid,
                  "n_tiles": cfg.schedule.n_tiles, **_simulation_scale(cfg, o, runs)},
        "sweep": {"n_tasks": res.n_tasks, "n_skipped": res.n_skipped},
        "timings_s": {"simulations_s": t_sim, "total_s": time.perf_counter() - t0},
        "outputs": files,
    }  # fmt: skip
    return write_summary(out, json_clean(summary))


def _simulation_scale(cfg: Config, o: dict, runs: list[tuple[int, Path]]) -> dict:
    """Fidelity, step and model version of the σ_u = 0 simulations: from the delay files'
    provenance when they were given (``delays``), else this run's configuration."""
    import tomllib

    from fullsim.mission.io import MODEL_VERSION, read_provenance

    if not o["delays"]:
        step = cfg.fastsim.step_ms if o["fidelity"] == "fast" else 1.0
        return {"fidelity": o["fidelity"], "step_ms": step, "model_version": MODEL_VERSION}
    meta = [read_provenance(path) for _, path in runs]
    fid = sorted({str(m.get("fidelity")) for m in meta})
    steps = sorted(
        {float(tomllib.loads(m.get("config_toml") or "").get("fastsim", {}).get("step_ms", 0.0))
         if m.get("fidelity") == "fast" else 1.0 for m in meta}
    )  # fmt: skip
    versions = sorted({str(m.get("model_version")) for m in meta})
    return {"fidelity": fid[0] if len(fid) == 1 else fid,
            "step_ms": steps[0] if len(steps) == 1 else steps,
            "model_version": versions[0] if len(versions) == 1 else versions}  # fmt: skip


def _knee_table(rows: pd.DataFrame, stats: pd.DataFrame, o: dict) -> tuple[pd.DataFrame, dict]:
    """One row per case: stats of seed 1, σ_k of each seed's joint fit, the seed scatter."""
    rows = rows.assign(sigma_u=rows["sigma_u_m"])
    fits, per_seed = {}, []
    for s, pts in rows.groupby("seed"):
        f = fit_knee(pts)
        fits[str(s)] = f
        per_seed += [{"case": c, "seed": s, "sigma_k_m": v, "sigma_k_err_m": f["sigma_k_err"][c]}
                     for c, v in f["sigma_k"].items()]  # fmt: skip
    ps = pd.DataFrame(per_seed)
    first = stats[stats["seed"] == stats["seed"].min()].set_index("case")
    out = []
    for name in o["cases"]:
        c = next(c for c in knee_cases() if c["name"] == name)
        m = ps[ps["case"] == name]
        r = first.loc[name]
        k1 = m[m["seed"] == m["seed"].min()].iloc[0]
        rec = {**{k: c[k] for k in ("kind", "ell", "draw", "amp", "norm")}, "case": name,
               "rms_per_sigma_u": r["rms_per_sigma_u"], "absorbed_fraction": r["absorbed_fraction"],
               "rms_left_per_sigma_u": r["rms_left_per_sigma_u"],
               "predicted_sigma_k_pm": 1e12 * r["predicted_sigma_k_m"],
               "sigma_k_pm": 1e12 * k1["sigma_k_m"], "sigma_k_err_pm": 1e12 * k1["sigma_k_err_m"],
               "n_seeds": len(m)}  # fmt: skip
        if len(m) > 1:
            rec["sigma_k_mean_pm"] = 1e12 * float(m["sigma_k_m"].mean())
            rec["sigma_k_seed_sd_pm"] = 1e12 * float(m["sigma_k_m"].std(ddof=1))
            rec["sigma_k_mean_err_pm"] = rec["sigma_k_seed_sd_pm"] / math.sqrt(len(m))
        rec["measured_over_predicted"] = rec["sigma_k_pm"] / rec["predicted_sigma_k_pm"]
        rec["sigma_k_per_realised_rms_pm"] = rec["sigma_k_pm"] * rec["rms_per_sigma_u"]
        rec["sigma_k_per_left_rms_pm"] = rec["sigma_k_pm"] * rec["rms_left_per_sigma_u"]
        out.append(rec)
    return pd.DataFrame(out), fits


def plot_knee(path: str | Path, table: pd.DataFrame) -> Path:
    """σ_k per unit realised RMS against ℓ: one curve per amplitude law and draw rule; the
    cubic normalisations as points; the predictions dashed."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 5.5), layout="constrained")
    ax = fig.add_subplot()
    f = table[table["kind"] == "field"]
    x0 = 0.003  # where ℓ = 0 (a draw per observation) is drawn on the log axis
    for (amp, draw), g in f.assign(rule=f["draw"].replace("obs", "")).groupby(["amp", "rule"]):
        if not draw:
            continue
        g = pd.concat([f[(f["amp"] == amp) & (f["draw"] == "obs")], g]).sort_values("ell")
        x = np.where(g["ell"] > 0, g["ell"], x0)
        y, e = g["sigma_k_per_realised_rms_pm"], g["sigma_k_err_pm"] * g["rms_per_sigma_u"]
        line = ax.errorbar(x, y, e, marker="o", capsize=3, label=f"{amp}, per {draw}")
        ax.plot(x, g["predicted_sigma_k_pm"] * g["rms_per_sigma_u"], ls="--",
                color=line[0].get_color(), alpha=0.6)  # fmt: skip
    for _, r in table[table["kind"] == "cubic"].iterrows():
        ax.errorbar([x0 * 0.6], [r["sigma_k_per_realised_rms_pm"]],
                    [r["sigma_k_err_pm"] * r["rms_per_sigma_u"]], marker="s", capsize=3,
                    ls="none", label=f"cubic ({r['norm']})")  # fmt: skip
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("correlation length ℓ / FoR radius (left: a draw per observation; cubic)")
    ax.set_ylabel("σ_k per unit realised RMS of the error (pm)")
    ax.set_title(
        "Knee of the catalog-error law (dashed: predicted from the part left by the tiles)"
    )
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    return Path(path)
