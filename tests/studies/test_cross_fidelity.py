"""The cross-fidelity check of the uncalibrated-delay study with its scatter measured (slow).

At the test scale (configs/study_uncalibrated_test.toml: 80 stars, 150 tiles; the check with
bright targets and 20 ms integrations), five noise realisations per fidelity: for every check
point (σ_u = 0 and 1.5 nm for each form) the mean full-minus-fast catalog error must lie within
three of its measured SE, the seed-to-seed scatter of the paired differences over √5.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.helpers import ROOT

TEST_STUDY = ROOT / "configs" / "study_uncalibrated_test.toml"


@pytest.mark.slow
def test_full_and_fast_agree_within_three_measured_se(tmp_path):
    from studies.registry import run_study

    s = run_study(
        "uncalibrated-delay", TEST_STUDY, tmp_path / "x", scheduler="synchronous",
        progress=False, **{"check.n_seeds": 5},
    )  # fmt: skip
    comp = s["check"]["full_vs_fast"]
    assert len(comp) == 3
    for c in comp:
        assert c["n_seeds"] == 5
        assert c["difference_se_from"].startswith("seed scatter")
        assert np.isfinite(c["difference_se_uas"]) and c["difference_se_uas"] > 0
        assert abs(c["difference_over_se"]) < 3.0, c
