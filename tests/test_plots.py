"""Each figure function writes a non-empty PNG of the expected size; ``bayescal fit --plot`` writes one too."""

from __future__ import annotations

import struct

import numpy as np
import pytest

import bayescal
from bayescal import plots
from bayescal.cli.main import main
from bayescal.errors import InputError
from bayescal.sim.sensor import simulate


def png_size(path) -> tuple[int, int]:
    """(width, height) from the PNG header; fails if the file is not a PNG."""
    data = open(path, "rb").read(32)
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    return struct.unpack(">II", data[16:24])


def assert_png(path, figsize, dpi=plots.DEFAULT_DPI, min_bytes=10_000):
    assert path.stat().st_size > min_bytes, f"{path.name} is nearly empty ({path.stat().st_size} bytes)"
    assert png_size(path) == (round(figsize[0] * dpi), round(figsize[1] * dpi))


@pytest.fixture(scope="module")
def accel():
    s = simulate("accel", n=600, noise=0.005, seed=3)
    return s, bayescal.fit(s.readings, "accel")


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plots.pyplot().close("all")


def test_cloud_3d(accel, tmp_path):
    s, cal = accel
    out = tmp_path / "c3.png"
    fig = plots.cloud_3d(s.readings, cal, raw_unit="counts", path=out)
    assert_png(out, (11, 5.2))
    assert len(fig.axes) == 2 and "calibrated" in fig.axes[1].get_title()


def test_cloud_2d(accel, tmp_path):
    s, cal = accel
    out = tmp_path / "c2.png"
    fig = plots.cloud_2d(s.readings, cal, path=out, figsize=(9, 6), dpi=80)
    assert_png(out, (9, 6), dpi=80)
    assert len(fig.axes) == 6
    assert fig.axes[3].get_xlabel() == "c_x (g)"


def test_ellipse_outline_touches_the_cloud(accel):
    """The fitted ellipsoid's xy shadow reaches as far as the raw readings do (within the noise)."""
    s, cal = accel
    centre, lin = plots.ellipsoid_map(cal)
    x, _ = plots._ellipse_outline(centre, lin, (0, 1))
    assert abs(x.max() - s.readings[:, 0].max()) < 0.03 * np.ptp(s.readings[:, 0])


def test_residual_histogram(accel, tmp_path):
    s, cal = accel
    from bayescal import model
    from bayescal.fitting.ols import paper_ols

    b, a = paper_ols(s.readings)
    out = tmp_path / "h.png"
    fig = plots.residual_histogram(s.readings, cal, others={"paper OLS": model.apply(s.readings, b, a)}, path=out)
    assert_png(out, (8, 4.5))
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert len(labels) == 3 and labels[-1].startswith("after")


def test_intervals_least_squares_and_posterior(accel, tmp_path):
    s, cal = accel
    out = tmp_path / "iv.png"
    plots.intervals(cal, truth=s.truth, raw_unit="counts", path=out)
    assert_png(out, (11, 1.9 * 3 + 1.0))
    # with a posterior summary (the shape posterior.py writes) a second row appears in every panel
    post = {k: {"mean": np.asarray(getattr(cal, k)), "sd": np.asarray(cal.uncertainty[k]),
                "hdi_low": np.asarray(getattr(cal, k)) - 2 * np.asarray(cal.uncertainty[k]),
                "hdi_high": np.asarray(getattr(cal, k)) + 2 * np.asarray(cal.uncertainty[k])}
            for k in ("offset", "scale", "misalignment", "matrix")}
    cal2 = bayescal.Calibration.from_json({**cal.to_json(), "posterior": post})
    fig = plots.intervals(cal2, path=tmp_path / "iv2.png")
    assert [t.get_text() for t in fig.axes[0].get_yticklabels()] == ["least squares", "posterior"]


def test_intervals_mark_undetermined(tmp_path):
    """A magnetometer seen over a 60° cap only: the plot must still draw (infinite or huge intervals)."""
    s = simulate("mag", n=400, noise=0.01, coverage="cap", seed=2)
    cal = bayescal.fit(s.readings, "mag")
    cal.uncertainty["offset"][2] = np.inf
    out = tmp_path / "ivu.png"
    fig = plots.intervals(cal, truth=s.truth, path=out)
    assert_png(out, (11, 1.9 * 3 + 1.0))
    assert any(t.get_text() == "undetermined" for t in fig.axes[2].texts)


def test_summary_figure(accel, tmp_path):
    s, cal = accel
    out = tmp_path / "sum.png"
    plots.summary_figure(s.readings, cal, path=out)
    assert_png(out, (15, 9.5))


def test_corner_needs_samples(accel):
    _, cal = accel
    with pytest.raises(InputError, match="no posterior samples"):
        plots.corner(cal)


def test_corner_from_a_datatree(accel, tmp_path):
    """The pair plot draws from any posterior DataTree with (chain, draw[, axis]) variables."""
    import xarray as xr

    _, cal = accel
    rng = np.random.default_rng(0)
    post = xr.Dataset(
        {"offset": (("chain", "draw", "axis"), cal.offset + rng.normal(0, 5, (2, 300, 3))),
         "sigma": (("chain", "draw"), 0.005 + rng.normal(0, 1e-4, (2, 300)))},
        coords={"chain": [0, 1], "draw": np.arange(300), "axis": ["x", "y", "z"]})
    cal.draws = xr.DataTree.from_dict({"posterior": post})
    try:
        out = tmp_path / "corner.png"
        fig = plots.corner(cal, reference={"offset": cal.offset}, path=out, figsize=(7, 7))
    finally:
        cal.draws = None
    assert_png(out, (7, 7))
    assert len([ax for ax in fig.axes if ax.has_data()]) == 10  # 4 marginals + 6 pairs


def test_fit_plot_cli(tmp_path, capsys):
    data = tmp_path / "mag.csv"
    simulate("mag", n=500, noise=0.01, seed=5).to_csv(data)
    out = tmp_path / "fit.png"
    assert main(["fit", str(data), "--plot", str(out)]) == 0
    assert "figure written to" in capsys.readouterr().out
    assert_png(out, (15, 9.5))


def test_fit_plot_cli_bad_folder(tmp_path, capsys):
    data = tmp_path / "acc.csv"
    simulate("accel", n=300, seed=1).to_csv(data)
    assert main(["fit", str(data), "--plot", str(tmp_path / "nope" / "fit.png")]) == 2
    err = capsys.readouterr().err
    assert "output folder does not exist" in err and "Traceback" not in err


def test_pair_summary_figure(tmp_path):
    joint = pytest.importorskip("bayescal.pair.joint")
    from bayescal.sim.pair import simulate_pair

    s = simulate_pair(n=300, seed=1)
    cal = joint.fit_pair(s.accel, s.mag)
    out = tmp_path / "pair.png"
    fig = plots.pair_summary_figure(s.accel, s.mag, cal, source="pair.csv", path=out)
    assert_png(out, (15, 9.5))
    assert "rotation" in fig._suptitle.get_text() and "dip" in fig._suptitle.get_text()
