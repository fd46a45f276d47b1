"""The ``simsim`` command line: thin wrappers over the packages (DESIGN, "Command line").

Each command validates its configuration before it writes anything, shows progress on long
work, and prints where its outputs went.  Invalid input exits with status 2 and one message.
"""

from __future__ import annotations

import contextlib
import sys
import time
from pathlib import Path
from typing import Annotated

import typer

from fullsim.mission.config import Config, ConfigError, load_config
from studies.allocator import tune_allocator

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="SIMsim: end-to-end simulator of a space astrometric interferometer.",
)

ConfigOpt = Annotated[Path | None, typer.Option("--config", help="TOML run file (configs/*.toml).")]
OutOpt = Annotated[Path, typer.Option("--out", help="Output directory.")]
SeedOpt = Annotated[
    int | None, typer.Option("--seed", help="Run seed (default: run.seed of the config).")
]


SchedulerOpt = Annotated[
    str | None,
    typer.Option(
        "--scheduler",
        help="Dask scheduler: tls://HOST:PORT (certificates below or in the Dask config), "
        "tcp://127.0.0.1:PORT on this machine, or 'synchronous' (in-process). Default: an "
        "embedded loopback cluster on TLS with temporary credentials.",
    ),
]
TlsCaOpt = Annotated[Path | None, typer.Option("--tls-ca-file", help="CA of the cluster (TLS).")]
TlsCertOpt = Annotated[Path | None, typer.Option("--tls-cert", help="Client certificate (TLS).")]
TlsKeyOpt = Annotated[Path | None, typer.Option("--tls-key", help="Client key (TLS).")]
InsecureOpt = Annotated[
    bool,
    typer.Option(
        "--insecure",
        help="Allow plain tcp:// to another host (Dask messages are pickles: anyone on the "
        "path can run code on the cluster).",
    ),
]
TimeoutOpt = Annotated[
    float, typer.Option("--scheduler-timeout", help="Seconds to reach --scheduler.")
]
WorkersOpt = Annotated[
    int | None,
    typer.Option("--workers", help="Workers of the embedded cluster (0: in-process)."),
]
ForceOpt = Annotated[
    bool,
    typer.Option("--force", help="Write into a folder holding other outputs or another run."),
]


@contextlib.contextmanager
def cluster(scheduler, tls_ca_file=None, tls_cert=None, tls_key=None, insecure=False,
            timeout_s=10.0, workers=None):  # fmt: skip
    """What to pass as ``scheduler``: None (embedded), "synchronous", or a connected Client.

    The scheduler is reached (or refused) here, in the driver, before any output is made; the
    worker count of the embedded cluster is checked too.  Closed at exit.
    """
    from studies.runner import SchedulerError, cluster_size, connect_scheduler

    if workers is not None and workers < 0:
        fail(f"--workers {workers}: must be >= 0 (0 runs in-process)")
    if workers:
        try:
            cluster_size(workers, 1)
        except ValueError as exc:
            fail(f"--workers {workers}: {exc}")
    if scheduler in (None, "synchronous"):
        yield scheduler
        return
    try:
        client = connect_scheduler(
            scheduler, tls_ca_file=tls_ca_file and str(tls_ca_file),
            tls_cert=tls_cert and str(tls_cert), tls_key=tls_key and str(tls_key),
            allow_insecure=insecure, timeout_s=timeout_s,
        )  # fmt: skip
    except SchedulerError as exc:
        fail(str(exc))
    try:
        yield client
    finally:
        client.close()


def run_errors() -> tuple[type[BaseException], ...]:
    """The errors a command reports as one line (exit 2): bad input, a busy folder, a task."""
    from studies.runner import RunDirError, TaskFailedError

    return (ValueError, ConfigError, RunDirError, TaskFailedError, FileNotFoundError)


@app.callback()
def _root() -> None:
    """SIMsim: end-to-end simulator of a space astrometric interferometer."""


def fail(message: str) -> None:
    """Print one error message and exit with status 2 (nothing has been written)."""
    typer.secho(f"error: {message}", err=True, fg=typer.colors.RED)
    raise typer.Exit(code=2)


def resolve(config: Path | None, seed: int | None) -> tuple[Config, int]:
    """Load and validate the configuration; apply a --seed override."""
    try:
        cfg = load_config(config)
        if seed is not None:
            cfg = cfg.with_overrides(run={"seed": seed})
    except ConfigError as exc:
        fail(str(exc))
    return cfg, cfg.run.seed


@app.command()
def schedule(
    config: ConfigOpt = None,
    out: OutOpt = Path("out/schedule"),
    seed: SeedOpt = None,
    force: ForceOpt = False,
):
    """Generate the catalogs and the observing schedule (model §2-3)."""
    from fullsim.mission.io import check_out_dir, command_line
    from studies.common import make_schedule_dir

    cfg, seed = resolve(config, seed)
    try:
        check_out_dir(out, "schedule", force)
        _, summary = make_schedule_dir(
            cfg, seed, out, command=command_line(),
            created=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        )  # fmt: skip
    except ValueError as exc:
        fail(str(exc))
    s = summary
    if s.get("mode") == "narrow_angle":
        typer.echo(_narrow_schedule_line(cfg, seed, s, out))
        return
    typer.echo(
        f"schedule '{cfg.run.name}' (seed {seed}): {s['n_tiles']} tiles, "
        f"{s['n_observations']} observations of {s['n_grid_stars']} grid stars "
        f"({s['obs_per_star_min']}-{s['obs_per_star_max']} per star, median "
        f"{s['obs_per_star_median']:.0f}), {s['targets_per_tile_mean']:.1f} targets per tile\n"
        f"  min Sun angle {s['min_sun_angle_deg']:.3f} deg, max target offset "
        f"{s['max_target_offset_deg']:.4f} deg, position-angle coverage "
        f"{s['position_angle_coverage']:.2f}, {s['wall_s']:.1f} s\n"
        f"  written to {out}/ (catalog_*.parquet, schedule_*.parquet, config.toml, "
        f"summary.json, sky.png)"
    )


def _narrow_schedule_line(cfg: Config, seed: int, s: dict, out: Path) -> str:
    failed = [k[len("check_") :] for k, v in s.items() if k.startswith("check_") and not v]
    return (
        f"narrow-angle schedule '{cfg.run.name}' (seed {seed}): {s['n_visits']} visits, "
        f"{s['n_orientations']} orientations of {s['dwells_per_orientation']} dwells "
        f"({s['target_dwells_per_orientation']} on the target) of {s['dwell_s']:g} s, "
        f"{s['n_observations']} observations\n"
        f"  references at {s['reference_distance_deg'][0]:.3f}-"
        f"{s['reference_distance_deg'][1]:.3f} deg, max guide offset "
        f"{s['max_guide_offset_deg']:.2f} deg, min Sun angle {s['min_sun_angle_deg']:.2f} deg, "
        f"roll {s['roll_deg'][0]:.6f} deg; checks "
        + ("passed" if s["checks_passed"] else "FAILED: " + ", ".join(failed))
        + f"\n  written to {out}/ (catalog_*.parquet, schedule_*.parquet, config.toml, "
        f"summary.json, sky.png)"
    )


@app.command()
def run(
    fidelity: Annotated[str, typer.Option("--fidelity", help="full (1 kHz) or fast (surrogate).")],
    schedule: Annotated[Path, typer.Option("--schedule", help="Schedule directory.")],
    config: ConfigOpt = None,
    out: OutOpt = Path("out/run"),
    seed: SeedOpt = None,
    tiles: Annotated[
        str | None, typer.Option("--tiles", help="Tile selection, e.g. 0-9,15 (default: all).")
    ] = None,
    device: Annotated[str, typer.Option("--device", help="cpu or cuda.")] = "cpu",
    batch: Annotated[
        int | None,
        typer.Option(
            "--batch", help="Observations per batch (default: 512 on a CPU, 4096 on a GPU)."
        ),
    ] = None,
    diagnostics: Annotated[
        bool, typer.Option("--diagnostics", help="Also write readouts/closure/fringes tables.")
    ] = False,
    scheduler: SchedulerOpt = None,
    tls_ca_file: TlsCaOpt = None,
    tls_cert: TlsCertOpt = None,
    tls_key: TlsKeyOpt = None,
    insecure: InsecureOpt = False,
    scheduler_timeout: TimeoutOpt = 10.0,
    workers: WorkersOpt = None,
    force: Annotated[
        bool,
        typer.Option("--force", help="Discard an earlier run with another config/seed, or "
                     "write into a folder holding other outputs."),
    ] = False,
):  # fmt: skip
    """Run the scheduled observations through a simulator; write delays.parquet (model §11)."""
    from studies.mission import parse_tiles, run_mission

    if config is None and (schedule / "config.toml").is_file():
        config = schedule / "config.toml"
    cfg, seed = resolve(config, seed)
    try:
        sel = parse_tiles(tiles)
    except ValueError as exc:
        fail(str(exc))
    with cluster(scheduler, tls_ca_file, tls_cert, tls_key, insecure, scheduler_timeout,
                 workers) as sched:  # fmt: skip
        try:
            s = run_mission(
                cfg, seed, fidelity, schedule, out, tiles=sel, device=device, batch=batch,
                diagnostics=diagnostics, scheduler=sched, n_workers=workers, overwrite=force,
            )  # fmt: skip
        except run_errors() as exc:
            fail(str(exc))
    rate = (
        f"{s['obs_ms_per_s']:.0f} observation-ms/s"
        if fidelity == "full"
        else f"{s['obs_steps_per_s']:.0f} observation-steps/s"
    )
    typer.echo(
        f"{fidelity}sim: {s['n_observations']} observations ({s['n_lock_loss']} with lock loss) "
        f"in {s['wall_s']:.1f} s, {rate}, device {s['device']}, batch {s['batch']}\n"
        f"  written to {out}/ (delays.parquet, summary.json, config.toml"
        + (", readouts/closure/fringes.parquet" if diagnostics else "")
        + ")"
    )


@app.command()
def gridfit(
    schedule: Annotated[Path, typer.Option("--schedule", help="Schedule directory.")],
    out: OutOpt = Path("out/gridfit"),
    delays: Annotated[
        Path | None, typer.Option("--delays", help="Delay file (model §11) to solve.")
    ] = None,
    synthetic_sigma_nm: Annotated[
        float | None,
        typer.Option("--synthetic-sigma-nm", help="Solve synthetic delays of this noise instead."),
    ] = None,
    config: ConfigOpt = None,
    seed: SeedOpt = None,
    baseline_length: Annotated[
        str | None,
        typer.Option("--baseline-length", help="fixed (default), global, per_tile (diagnostic)."),
    ] = None,
    force: ForceOpt = False,
):
    """Global grid solution of a delay file, scored against the truth (model §13)."""
    from gridfit.app import run_gridfit

    if (delays is None) == (synthetic_sigma_nm is None):
        fail("give exactly one of --delays FILE or --synthetic-sigma-nm SIGMA")
    try:
        s = run_gridfit(
            out, schedule, delays_path=delays, synthetic_sigma_nm=synthetic_sigma_nm,
            config=config, seed=seed, baseline_length=baseline_length, force=force,
        )  # fmt: skip
    except run_errors() as exc:
        fail(str(exc))
    typer.echo(
        f"gridfit: {s['n_stars']} stars, {s['n_tiles']} tiles, {s['n_observations']} "
        f"observations, {s['iterations']} iterations, chi2/dof {s['chi2_reduced']:.3f}\n"
        f"  catalog error: position {s['err_pos_uas']:.3f} µas (lon {s['err_lon_uas']:.3f}, "
        f"lat {s['err_lat_uas']:.3f}), proper motion {s['err_pm_lon_uas_per_yr']:.3f} / "
        f"{s['err_pm_lat_uas_per_yr']:.3f} µas/yr, parallax {s['err_plx_uas']:.3f} µas; "
        f"actual/formal {s['actual_over_formal_pos']:.2f}\n"
        f"  {s['wall_s']:.1f} s, peak {s['peak_rss_mb']:.0f} MB; written to {out}/"
    )


@app.command("narrow-angle-fit")
def narrow_angle_fit(
    schedule: Annotated[Path, typer.Option("--schedule", help="Narrow-angle schedule directory.")],
    delays: Annotated[Path, typer.Option("--delays", help="Delay file (model §11) to solve.")],
    out: OutOpt = Path("out/narrow_fit"),
    order: Annotated[
        int | None,
        typer.Option("--order", help="Polynomial order per orientation (default: the config's)."),
    ] = None,
    rotation: Annotated[
        bool,
        typer.Option("--rotation", help="Also fit each orientation's baseline rotation (yaw)."),
    ] = False,
    force: ForceOpt = False,
):
    """Per-visit narrow-angle solution of a delay file, scored against the truth (model §17)."""
    from fullsim.mission.schedule import read_schedule
    from gridfit.narrow import run_narrow_fit

    try:
        if order is None:
            meta = read_schedule(schedule)["meta"]
            order = _config_from_meta(meta).narrow_angle.order
        s = run_narrow_fit(delays, schedule, out, order=order, overwrite=force, rotation=rotation)
    except (*run_errors(), FileExistsError) as exc:
        fail(str(exc))

    def f(key: str, fmt: str = ".3g") -> str:
        v = s.get(key)
        return "n/a" if v is None else format(v, fmt)

    typer.echo(
        f"narrow-angle fit (order {s['order']}{', rotation terms' if rotation else ''}): "
        f"{s['n_visits_solved']} of {s['n_visits']} "
        f"visits solved, {s['n_obs']} observations ({s['n_excluded']} excluded)\n"
        f"  target error per visit (RMS): xi {f('rms_err_xi_uas')} +- {f('rms_err_xi_uas_unc')}"
        f" uas, eta {f('rms_err_eta_uas')} +- {f('rms_err_eta_uas_unc')} uas; formal "
        f"{f('mean_sigma_xi_uas')} / {f('mean_sigma_eta_uas')} uas; actual/formal "
        f"{f('actual_over_formal_pooled')}; chi2/dof {f('chi2_reduced_mean')}\n"
        f"  written to {out}/ (visits.parquet, stars.parquet, summary.json)"
    )


def _config_from_meta(meta: dict) -> Config:
    import tomllib

    from fullsim.mission.config import config_from_dict

    text = (meta or {}).get("config_toml")
    return config_from_dict(tomllib.loads(text)) if text else Config()


@app.command()
def demo(
    config: ConfigOpt = Path("configs/demo.toml"),
    out: OutOpt = Path("runs/demo"),
    seed: SeedOpt = None,
    workers: WorkersOpt = None,
    force: ForceOpt = False,
):
    """The end-to-end demo: schedule → fastsim → gridfit → score, plus one fullsim
    observation's feed-forward diagnostics."""
    from fullsim.mission.io import check_out_dir

    cfg, seed = resolve(config, seed)
    with cluster(None, workers=workers):
        pass
    try:
        check_out_dir(out, "demo", force)
        _demo(cfg, seed, out, workers)
    except run_errors() as exc:
        fail(str(exc))


def _demo(cfg: Config, seed: int, out: Path, workers: int | None) -> dict:
    """The demo's four steps and its report (inputs already checked)."""
    from fullsim.mission.io import command_line, write_json_atomic
    from gridfit.app import run_gridfit
    from studies.common import make_schedule_dir
    from studies.mission import run_mission
    from studies.registry import run_study

    t0 = time.perf_counter()
    sched_dir, fast_dir, fit_dir, ff_dir = (out / n for n in ("schedule", "fastsim", "gridfit",
                                                              "feedforward"))  # fmt: skip
    typer.echo(f"[1/4] schedule ({cfg.schedule.n_tiles} tiles) -> {sched_dir}")
    sched, _ = make_schedule_dir(cfg, seed, sched_dir, command=command_line())
    typer.echo(f"[2/4] fastsim at {cfg.fastsim.step_ms:g} ms over "
               f"{len(sched.obs_true)} observations -> {fast_dir}")  # fmt: skip
    fast = run_mission(cfg, seed, "fast", sched_dir, fast_dir, batch=512, n_workers=workers,
                       overwrite=True)  # fmt: skip
    typer.echo(f"[3/4] gridfit -> {fit_dir}")
    fit = run_gridfit(fit_dir, sched_dir, delays_path=fast_dir / "delays.parquet", config=cfg,
                      seed=seed, progress=False)  # fmt: skip
    typer.echo(f"[4/4] fullsim: feed-forward study of one observation -> {ff_dir}")
    ff = run_study("feed-forward", cfg, ff_dir, seed=seed, schedule_dir=str(sched_dir),
                   progress=False)  # fmt: skip
    wall = time.perf_counter() - t0
    summary = {
        "command": command_line(),
        "seed": seed,
        "wall_s": wall,
        "n_observations": fast["n_observations"],
        "fastsim_wall_s": fast["wall_s"],
        "gridfit": {k: fit[k] for k in ("err_pos_uas", "err_lon_uas", "err_lat_uas",
                                        "err_pm_lon_uas_per_yr", "err_pm_lat_uas_per_yr",
                                        "err_plx_uas", "actual_over_formal_pos", "iterations",
                                        "chi2_reduced", "wall_s")},
        "feedforward": {k: v for k, v in ff.items() if k != "outputs"},
    }  # fmt: skip
    write_json_atomic(out / "summary.json", summary)
    g = summary["gridfit"]
    typer.echo(
        f"\ncatalog error after the grid fit ({fast['n_observations']} observations, "
        f"{cfg.fastsim.step_ms:g} ms surrogate):\n"
        f"  positions {g['err_pos_uas']:.2f} µas (λcosβ {g['err_lon_uas']:.2f}, β "
        f"{g['err_lat_uas']:.2f}); proper motions {g['err_pm_lon_uas_per_yr']:.2f} / "
        f"{g['err_pm_lat_uas_per_yr']:.2f} µas/yr; parallax {g['err_plx_uas']:.2f} µas; "
        f"actual/formal {g['actual_over_formal_pos']:.2f}\n"
        f"plots: {sched_dir / 'sky.png'}, {fit_dir / 'errors.png'}"
        + "".join(f", {p}" for p in ff.get("outputs", {}).values() if str(p).endswith(".png"))
        + f"\nsummary: {out / 'summary.json'}; total {wall:.0f} s"
    )
    return summary


@app.command()
def study(
    name: Annotated[
        str,
        typer.Argument(
            help="uncalibrated-delay, white-light-bias, feed-forward, calibration or knee."
        ),
    ],
    config: Annotated[
        Path | None,
        typer.Option("--config", help="Study TOML (configs/study_*.toml; [study] = options)."),
    ] = None,
    out: OutOpt = Path("out/study"),
    seed: SeedOpt = None,
    scheduler: SchedulerOpt = None,
    tls_ca_file: TlsCaOpt = None,
    tls_cert: TlsCertOpt = None,
    tls_key: TlsKeyOpt = None,
    insecure: InsecureOpt = False,
    scheduler_timeout: TimeoutOpt = 10.0,
    workers: WorkersOpt = None,
    force: ForceOpt = False,
    option: Annotated[
        list[str] | None,
        typer.Option(
            "--option",
            help="A study option KEY=VALUE (VALUE in TOML syntax), over the file's [study]; "
            "repeatable, e.g. --option 'forms=[\"cubic\"]' --option check.enabled=false.",
        ),
    ] = None,
):
    """Run a study of model §15: results table (Parquet + CSV), summary.json and plots."""
    from fullsim.mission.io import check_out_dir
    from studies.common import parse_option
    from studies.registry import run_study

    t0 = time.perf_counter()
    try:
        check_out_dir(out, "study", force)
        options = dict(parse_option(text) for text in option or [])
    except ValueError as exc:
        fail(str(exc))
    with cluster(scheduler, tls_ca_file, tls_cert, tls_key, insecure, scheduler_timeout,
                 workers) as sched:  # fmt: skip
        try:
            s = run_study(
                name, config, out, seed=seed, scheduler=sched, n_workers=workers, **options
            )
        except run_errors() as exc:
            fail(str(exc))
    keys = [k for k in ("sigma0_uas", "sigma0_err_uas", "sigma_k_pm", "sigma_k_err_pm") if k in s]
    head = ", ".join(f"{k} = {s[k]:.4g}" for k in keys)
    typer.echo(
        f"study {name}: {head or 'done'} in {time.perf_counter() - t0:.0f} s\n"
        f"  written to {out}/ "
        + ", ".join(sorted(Path(p).name for p in s.get("outputs", {}).values()))
    )


@app.command()
def calibrate(
    config: ConfigOpt = None,
    out: Annotated[
        Path | None, typer.Option("--out", help="Calibration file to write (JSON).")
    ] = None,
    seed: SeedOpt = None,
    mags: Annotated[str, typer.Option("--mags", help="Science magnitudes.")] = "7,8,9,10,11,12",
    n_per_mag: Annotated[int, typer.Option("--n-per-mag", help="Observations each.")] = 8,
    batch: Annotated[int, typer.Option("--batch", help="Observations per task.")] = 8,
    scheduler: SchedulerOpt = None,
    tls_ca_file: TlsCaOpt = None,
    tls_cert: TlsCertOpt = None,
    tls_key: TlsKeyOpt = None,
    insecure: InsecureOpt = False,
    scheduler_timeout: TimeoutOpt = 10.0,
    workers: WorkersOpt = None,
    show: Annotated[
        bool, typer.Option("--show", help="Print the calibration in use as JSON and exit.")
    ] = False,
    file: Annotated[
        Path | None, typer.Option("--file", help="With --show: the file (default: shipped).")
    ] = None,
):
    """Recalibrate the surrogate's white-light law from full-simulator runs (model §14)."""
    import json as _json

    from fastsim.law import DEFAULT_CALIBRATION, REQUIRED_FIELDS, load_law

    if show:
        try:
            _, rec = load_law(file)
        except ValueError as exc:
            fail(str(exc))
        keys = list(REQUIRED_FIELDS) + ["chi2_reduced", "magnitudes", "wall_s"]
        shown = {k: rec[k] for k in keys if k in rec}
        shown["file"] = str(file or DEFAULT_CALIBRATION)
        typer.echo(_json.dumps(shown, indent=2))
        return
    from calibrate.core import check_calibration_options, run_calibration, summary_line
    from fullsim.mission.io import MODEL_VERSION, code_version, command_line
    from studies.runner import runner_map

    cfg, seed = resolve(config, seed)
    out = out or Path("out/calibration/white_light_calibration.json")
    try:
        mag_list = check_calibration_options(mags, n_per_mag, batch)
        if out.is_dir():
            raise ValueError(f"--out {str(out)!r} is a folder; give the calibration file's path")
    except ValueError as exc:
        fail(str(exc))
    run_dir = out.with_suffix(".run")
    fp = {"seed": seed, "stage": "calibrate", "mags": mag_list, "n_per_mag": n_per_mag,
          "model_version": MODEL_VERSION}  # fmt: skip
    with cluster(scheduler, tls_ca_file, tls_cert, tls_key, insecure, scheduler_timeout,
                 workers) as sched:  # fmt: skip
        try:
            rec = run_calibration(
                cfg, seed, out, magnitudes=mag_list, n_per_mag=n_per_mag, batch=batch,
                map_tasks=runner_map(run_dir, fp, sched, workers, "calibration batches"),
                command=command_line(), plot_path=out.with_suffix(".png"),
                code_version=code_version(),
            )  # fmt: skip
        except run_errors() as exc:
            fail(str(exc))
    typer.echo(summary_line(rec, out))


def _usage_errors() -> tuple[type[BaseException], ...]:
    """Click's usage-error class (typer vendors its own copy of click in recent versions)."""
    import importlib

    found = []
    for name in ("typer._click.exceptions", "click.exceptions"):
        try:
            found.append(importlib.import_module(name).UsageError)
        except (ImportError, AttributeError):
            pass
    return tuple(found)


def main(argv: list[str] | None = None) -> None:
    """Entry point of the ``simsim`` console script.

    Usage errors (an unknown option, a value of the wrong type) are reported like every other
    input error: one line on stderr, exit status 2.
    """
    # This process runs the in-process tasks, the grid fit and the embedded scheduler: keep
    # freed temporaries mapped (studies.allocator; the workers do it in the runner's plugin).
    tune_allocator()
    try:
        rc = app(args=argv, prog_name="simsim", standalone_mode=False)
    except _usage_errors() as exc:
        ctx = getattr(exc, "ctx", None)
        hint = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
        message = " ".join(exc.format_message().split())
        typer.secho(f"error: {message}{hint}", err=True, fg=typer.colors.RED)
        sys.exit(2)
    except (KeyboardInterrupt, typer.Abort):
        sys.exit(130)
    sys.exit(rc if isinstance(rc, int) else 0)


__all__ = ["app", "main"]
