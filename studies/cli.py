"""The ``simsim`` command line: thin wrappers over the packages (DESIGN, "Command line").

Each command validates its configuration before it writes anything, shows progress on long
work, and prints where its outputs went.  Invalid input exits with status 2 and one message.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Annotated

import typer

from fullsim.config import Config, ConfigError, dump_config, load_config

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="SIMsim: end-to-end simulator of a space astrometric interferometer.",
)

ConfigOpt = Annotated[
    Path | None, typer.Option("--config", help="TOML run file (configs/*.toml).")
]
OutOpt = Annotated[Path, typer.Option("--out", help="Output directory.")]
SeedOpt = Annotated[
    int | None, typer.Option("--seed", help="Run seed (default: run.seed of the config).")
]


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
def schedule(config: ConfigOpt = None, out: OutOpt = Path("out/schedule"), seed: SeedOpt = None):
    """Generate the catalogs and the observing schedule (SPEC 2-3)."""
    from fullsim.provenance import command_line, write_json_atomic, write_text_atomic
    from fullsim.schedule import make_schedule, write_schedule
    from studies.plots import plot_sky

    cfg, seed = resolve(config, seed)
    t0 = time.perf_counter()
    try:
        sched = make_schedule(cfg, seed)
    except ValueError as exc:
        fail(str(exc))
    out.mkdir(parents=True, exist_ok=True)
    write_schedule(sched, cfg, out, seed)
    write_text_atomic(out / "config.toml", dump_config(cfg))
    plot_sky(
        out / "sky.png",
        sched.fields,
        sched.catalog_true,
        sched.obs_true,
        title=f"{cfg.run.name}: {len(sched.obs_true)} observations in {cfg.schedule.n_tiles} tiles",
    )
    summary = dict(sched.summary)
    summary.update(
        seed=seed,
        command=command_line(),
        created=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        wall_s=time.perf_counter() - t0,
    )
    write_json_atomic(out / "summary.json", summary)
    s = summary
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


def main() -> None:
    """Entry point of the ``simsim`` console script."""
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)


__all__ = ["app", "main"]
