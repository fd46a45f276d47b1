"""``simsim gridfit`` driver (model §13): outputs, ICRS export, bad inputs that write nothing."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fullsim.mission.config import Config, dump_config
from fullsim.mission.io import read_parquet, read_provenance, write_parquet, write_text_atomic
from fullsim.mission.schedule import make_schedule, write_schedule
from gridfit.app import SUMMARY_KEYS, run_gridfit
from gridfit.export import ecliptic_to_icrs

OUTPUTS = (
    "catalog_estimated.parquet",
    "tiles_estimated.parquet",
    "catalog_estimated.ecsv",
    "errors.png",
    "config.toml",
    "summary.json",
)


@pytest.fixture(scope="module")
def sched_dir(tmp_path_factory):
    cfg = Config().with_overrides(
        run=dict(name="gridfit-app", seed=5),
        sky=dict(n_grid=150, n_guide=300),
        schedule=dict(n_tiles=300, n_fields=30, for_radius_deg=30.0, max_targets=20),
    )
    d = tmp_path_factory.mktemp("sched")
    sched = make_schedule(cfg, 5)
    write_schedule(sched, cfg, d, 5)
    write_text_atomic(d / "config.toml", dump_config(cfg))
    return d


@pytest.fixture(scope="module")
def synthetic_run(sched_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("out") / "fit"
    summary = run_gridfit(out, sched_dir, synthetic_sigma_nm=0.35, progress=False)
    return out, summary


def test_synthetic_run_writes_every_output(synthetic_run):
    out, summary = synthetic_run
    for name in OUTPUTS + ("delays_synthetic.parquet", "tiles_true.parquet"):
        assert (out / name).is_file(), name
    assert not list(out.glob(".*.tmp"))
    on_disk = json.loads((out / "summary.json").read_text())
    for key in SUMMARY_KEYS:
        assert key in on_disk, key
        assert np.isfinite(on_disk[key]), key
    assert on_disk["success"] and on_disk["n_stars"] == 150
    assert on_disk["err_pos_uas"] == pytest.approx(
        np.sqrt((on_disk["err_lon_uas"] ** 2 + on_disk["err_lat_uas"] ** 2) / 2)
    )
    assert "no net rotation and no net spin" in on_disk["gauge"]
    cat = read_parquet(out / "catalog_estimated.parquet")
    assert len(cat) == 150
    for col in ("lon_rad", "sigma_lon_uas", "err_lon_uas", "err_plx_uas", "n_obs"):
        assert col in cat.columns
    # The per-star errors are the ones summarised.
    assert np.sqrt(np.mean(cat["err_plx_uas"] ** 2)) == pytest.approx(on_disk["err_plx_uas"])
    meta = read_provenance(out / "catalog_estimated.parquet")
    assert meta["stage"] == "gridfit" and "t_ref_s" in meta
    assert len(read_parquet(out / "tiles_estimated.parquet")) == on_disk["n_tiles"]


def test_ecsv_export_has_units_and_icrs_coordinates(synthetic_run):
    import astropy.units as u
    from astropy.table import Table

    out, _ = synthetic_run
    t = Table.read(out / "catalog_estimated.ecsv", format="ascii.ecsv")
    cat = read_parquet(out / "catalog_estimated.parquet")
    assert t["lon"].unit == u.deg and t["pmra"].unit == u.mas / u.yr
    assert t["sigma_lon_coslat"].unit == u.uas
    # Full float64 precision survives the text file (1e-11 deg ≈ 0.04 µas).
    np.testing.assert_allclose(np.radians(np.asarray(t["lon"])), cat["lon_rad"], rtol=0, atol=1e-15)
    # Independent reference: ICRS ≈ ecliptic rotated about x by the J2000 obliquity
    # (84381.406″, IAU 2006); astropy adds the ICRS frame bias (< 0.03″) and precession-model
    # details, far inside 0.1″.
    eps = np.radians(84381.406 / 3600.0)
    lon, lat = cat["lon_rad"].to_numpy(), cat["lat_rad"].to_numpy()
    v = np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], axis=1)
    R = np.array([[1, 0, 0], [0, np.cos(eps), -np.sin(eps)], [0, np.sin(eps), np.cos(eps)]])
    w = v @ R.T
    ra = np.radians(np.asarray(t["ra"]))
    dec = np.radians(np.asarray(t["dec"]))
    got = np.stack([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)], axis=1)
    sep_arcsec = np.degrees(np.linalg.norm(got - w, axis=1)) * 3600
    assert sep_arcsec.max() < 0.1
    # Proper motions keep their length under a rotation.
    np.testing.assert_allclose(
        np.hypot(t["pmra"], t["pmdec"]), np.hypot(t["pm_lon_coslat"], t["pm_lat"]), rtol=1e-9
    )


def test_ecliptic_pole_and_equinox_land_where_expected():
    r = ecliptic_to_icrs(np.array([0.0, 0.0]), np.array([0.0, np.pi / 2]), np.zeros(2), np.zeros(2))
    # Ecliptic north pole: RA 18h, Dec 90° − obliquity; equinox: RA = Dec = 0 (to the bias).
    assert r["ra_deg"][1] == pytest.approx(270.0, abs=1e-4)
    assert r["dec_deg"][1] == pytest.approx(90.0 - 84381.406 / 3600.0, abs=1e-4)
    assert abs((r["ra_deg"][0] + 180) % 360 - 180) < 1e-4 and abs(r["dec_deg"][0]) < 1e-4


def test_delay_file_gives_the_same_catalog_as_in_memory_synthetic(
    synthetic_run, sched_dir, tmp_path
):
    out, summary = synthetic_run
    again = run_gridfit(
        tmp_path / "fit2", sched_dir, delays_path=out / "delays_synthetic.parquet", progress=False
    )
    a = read_parquet(out / "catalog_estimated.parquet")
    b = read_parquet(tmp_path / "fit2" / "catalog_estimated.parquet")
    np.testing.assert_array_equal(a["star_id"], b["star_id"])
    np.testing.assert_allclose(a["lon_rad"], b["lon_rad"], rtol=0, atol=1e-16)
    assert again["err_pos_uas"] == pytest.approx(summary["err_pos_uas"], rel=1e-9)
    assert "delays_synthetic.parquet" not in again["outputs"]


def _bad(delays, kind):
    d = delays.copy()
    if kind == "nan":
        d.loc[5, "delay_m"] = np.nan
        return d, "delay_m.*NaN"
    if kind == "unknown_star":
        d.loc[3, "star_id"] = 999_999
        return d, "unknown star id.*999999"
    if kind == "unknown_tile":
        d.loc[3, "tile_id"] = 777_777
        return d, "unknown tile id.*777777"
    if kind == "zero_sigma":
        d.loc[7, "sigma_m"] = 0.0
        return d, "sigma_m.*non-positive"
    if kind == "negative_sigma":
        d.loc[7, "sigma_m"] = -1e-9
        return d, "sigma_m.*non-positive"
    raise AssertionError(kind)


@pytest.mark.parametrize(
    "kind", ["nan", "unknown_star", "unknown_tile", "zero_sigma", "negative_sigma"]
)
def test_bad_delay_files_raise_and_write_nothing(synthetic_run, sched_dir, tmp_path, kind):
    out, _ = synthetic_run
    delays = read_parquet(out / "delays_synthetic.parquet")
    bad, pattern = _bad(delays, kind)
    path = write_parquet(bad, tmp_path / "bad.parquet", {"stage": "test"})
    target = tmp_path / "never"
    with pytest.raises(ValueError, match=pattern):
        run_gridfit(target, sched_dir, delays_path=path, progress=False)
    assert not target.exists()


def test_disconnected_network_raises_and_writes_nothing(synthetic_run, sched_dir, tmp_path):
    out, _ = synthetic_run
    delays = read_parquet(out / "delays_synthetic.parquet")
    sched = read_parquet(sched_dir / "schedule_apriori.parquet")
    # Keep only tiles pointing beyond ±50° latitude: their 30° fields cannot share a star.
    bz = sched.drop_duplicates("tile_id").set_index("tile_id")["boresight_z"]
    polar = bz.index[np.abs(bz.to_numpy()) > np.sin(np.radians(50))]
    path = write_parquet(
        delays[delays["tile_id"].isin(polar)], tmp_path / "caps.parquet", {"stage": "test"}
    )
    target = tmp_path / "never"
    with pytest.raises(ValueError, match="not connected"):
        run_gridfit(target, sched_dir, delays_path=path, progress=False)
    assert not target.exists()


def test_argument_errors(sched_dir, tmp_path):
    with pytest.raises(ValueError, match="exactly one"):
        run_gridfit(tmp_path / "x", sched_dir, progress=False)
    with pytest.raises(ValueError, match="exactly one"):
        run_gridfit(tmp_path / "x", sched_dir, delays_path="a", synthetic_sigma_nm=0.3)
    with pytest.raises(ValueError, match="must be > 0"):
        run_gridfit(tmp_path / "x", sched_dir, synthetic_sigma_nm=0.0)
    with pytest.raises(ValueError, match="does not exist"):
        run_gridfit(tmp_path / "x", tmp_path / "nowhere", synthetic_sigma_nm=0.3)
    with pytest.raises(ValueError, match="does not exist"):
        run_gridfit(tmp_path / "x", sched_dir, delays_path=tmp_path / "missing.parquet")
    with pytest.raises(ValueError, match="baseline_length"):
        run_gridfit(tmp_path / "x", sched_dir, synthetic_sigma_nm=0.3, baseline_length="free")
    assert not (tmp_path / "x").exists()
