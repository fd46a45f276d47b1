"""Fixtures shared by the grid-fit tests."""

from __future__ import annotations

import pytest

from fullsim.mission.config import Config
from fullsim.mission.schedule import make_schedule


@pytest.fixture(scope="module")
def small():
    """A widened-FoR network: 150 stars, 300 tiles, ~10 targets per tile, ~20 obs per star."""
    cfg = Config().with_overrides(
        sky=dict(n_grid=150, n_guide=300),
        schedule=dict(n_tiles=300, n_fields=30, for_radius_deg=30.0, max_targets=20),
    )
    return make_schedule(cfg, 3)
