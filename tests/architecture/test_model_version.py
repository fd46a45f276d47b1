"""The model version changes whenever the numbers do (so resumable runs are keyed honestly).

A run resumes when its configuration, seed and :data:`fullsim.mission.io.MODEL_VERSION` match
(not the git commit: a docs-only commit must not break a long run).  That is safe only if the
version is bumped whenever the numbers a run produces change.  This test holds it: it
simulates a few observations of the test configuration with both fidelities and compares the
hash of their delay tables (data only, not provenance) with the one recorded for the current
model version in ``tests/data/model_hashes.json``.

When it fails: if the change of numbers is intended, bump ``MODEL_VERSION`` and record the
new hashes (the failure message prints them); if not, the change has a bug.  The hashes are
of float64 results on the project's CPU build of torch, and another CPU or torch build rounds
differently (an AVX2 AMD machine and the earlier development machine give different bytes for
the same code), so they are recorded per platform (:func:`platform_key`): the test passes when
the current hashes equal one recorded entry of this model version, fails when they do not and
the current platform has an entry (the numbers changed), and is skipped, saying what to record,
on a platform without an entry (it cannot tell a code change from a rounding change there).
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pandas as pd
import pytest

from fullsim.mission.io import MODEL_VERSION
from tests.helpers import CONFIGS, ROOT

HASHES = ROOT / "tests" / "data" / "model_hashes.json"


def table_hash(df: pd.DataFrame) -> str:
    """SHA-256 of a table's columns (name and bytes), in name order."""
    h = hashlib.sha256()
    for col in sorted(df.columns):
        h.update(col.encode())
        h.update(np.ascontiguousarray(df[col].to_numpy()).tobytes())
    return h.hexdigest()


def _delays(fidelity: str) -> pd.DataFrame:
    from fastsim.run import simulate_batch_fast
    from fullsim.mission.config import load_config
    from fullsim.mission.schedule import make_schedule
    from fullsim.run import simulate_batch

    cfg = load_config(CONFIGS / "test.toml")
    if fidelity == "full":
        cfg = cfg.with_overrides(schedule={"integration_s": 0.5})
    s = make_schedule(cfg)
    rows = slice(0, 24) if fidelity == "fast" else slice(0, 3)
    rt = s.obs_true.iloc[rows].reset_index(drop=True)
    ra = s.obs_apriori.iloc[rows].reset_index(drop=True)
    mags = s.catalog_true["mag"].to_numpy()
    gm = mags[np.stack([rt["guide_a_id"], rt["guide_b_id"]], axis=1)]
    sim = simulate_batch_fast if fidelity == "fast" else simulate_batch
    return sim(cfg, cfg.run.seed, rt, ra, gm).delays


@pytest.fixture(scope="module")
def current() -> dict:
    return {"model_version": MODEL_VERSION, **{f: table_hash(_delays(f)) for f in ("fast", "full")}}


def test_table_hash_sees_one_ulp():
    df = pd.DataFrame({"delay_m": [1.0, 2.0]})
    moved = df.assign(delay_m=np.nextafter(df["delay_m"].to_numpy(), 3.0))
    assert table_hash(df) != table_hash(moved)
    assert table_hash(df) == table_hash(df.copy())


def platform_key() -> str:
    """The CPU capability torch dispatches to, the CPU model and the torch version."""
    import platform

    import torch

    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            names = [ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")]
        model = names[0] if names else model
    except OSError:
        pass
    return f"{torch.backends.cpu.get_cpu_capability()}|{model}|torch {torch.__version__}"


def test_delays_change_only_with_the_model_version(current):
    recorded = json.loads(HASHES.read_text())
    key = platform_key()
    entry = {"fast": current["fast"], "full": current["full"]}
    hint = (
        f'record in {HASHES.relative_to(ROOT)}: "model_version": "{MODEL_VERSION}" and '
        f'under "platforms": {json.dumps({key: entry})}'
    )
    if recorded["model_version"] != MODEL_VERSION:
        pytest.fail(f"MODEL_VERSION is now {MODEL_VERSION}: {hint}")
    platforms = recorded["platforms"]
    if entry in platforms.values():
        return
    if key not in platforms:
        pytest.skip(f"no delay hashes recorded for platform {key!r}: {hint}")
    for fidelity in ("fast", "full"):
        assert current[fidelity] == platforms[key][fidelity], (
            f"the {fidelity} simulator's delays changed but MODEL_VERSION "
            f"({MODEL_VERSION}) did not: bump it if the change is intended, then {hint}"
        )
