"""Plots draw on a given Axes or write a PNG; neither selects a matplotlib backend."""

from __future__ import annotations

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from studies.api import plot_catalog_error
from studies.plots import plot_sky


def _sky_inputs():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(5, 3))
    fields = v / np.linalg.norm(v, axis=1, keepdims=True)
    cat = pd.DataFrame(
        {
            "star_id": np.arange(4),
            "lon_rad": [0.1, 1.0, 2.0, -1.0],
            "lat_rad": [0.0, 0.5, -0.5, 0.2],
            "is_guide": [False, False, False, True],
        }
    )
    obs = pd.DataFrame({"star_id": [0, 0, 1, 2, 2, 2]})
    return fields, cat, obs


def test_sky_on_an_axes_and_to_a_file(tmp_path):
    fields, cat, obs = _sky_inputs()
    fig = Figure()
    ax = fig.add_subplot(projection="mollweide")
    assert plot_sky(ax, fields, cat, obs, title="t") is ax
    # Field centres, then the grid stars (3, not the guide) coloured by their counts 2, 1, 3.
    assert len(ax.collections) == 2
    np.testing.assert_array_equal(ax.collections[1].get_array(), [2, 1, 3])
    path = plot_sky(tmp_path / "sky.png", fields, cat, obs)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_catalog_error_on_an_axes_and_to_a_file(tmp_path):
    ax = Figure().subplots()
    assert plot_catalog_error(ax, [0, 1], [2.0, 3.0], [0.1, 0.2], xlabel="x") is ax
    assert ax.get_xlabel() == "x"
    path = plot_catalog_error(tmp_path / "e.png", [0, 1, 10], [1, 2, 3], xlabel="x", logx=True)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
