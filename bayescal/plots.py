"""Figures: the cloud before and after (the paper's Figs. 2–3), residuals, parameter intervals, corner plots.

Every function returns a :class:`matplotlib.figure.Figure` and, given
``path=``, also writes it as a PNG of exactly ``figsize × dpi`` pixels (no
tight cropping, so the size is predictable). matplotlib loads on the first
call, with the non-interactive Agg backend when there is no display and no
notebook, so the functions work on a headless machine and inside Jupyter alike.

- :func:`cloud_3d` — raw cloud on the fitted ellipsoid, calibrated cloud on the reference sphere
- :func:`cloud_2d` — the same as xy, xz, yz projections (ellipse / circle outlines)
- :func:`residual_histogram` — ``|c| − F`` before (raw cloud about its best sphere) and after
- :func:`intervals` — per-parameter least-squares intervals and, when sampled, posterior HDIs
- :func:`corner` — the posterior pair plot (arviz) from ``cal.draws``
- :func:`summary_figure` — one page for ``bayescal fit FILE --plot out.png``
- :func:`pair_summary_figure` — the same for an accelerometer + magnetometer pair (``--sensor both``)

``raw`` is always the (n, 3) array that was fitted, ``cal`` the
:class:`~bayescal.calibration.Calibration`.
"""

from __future__ import annotations

import os
import sys

import numpy as np

from bayescal import model as _model
from bayescal.errors import InputError
from bayescal.readings.sphere_coverage import sphere_fit
from bayescal.vocabulary import AXES

RAW_COLOUR = "tab:red"
CAL_COLOUR = "tab:blue"
SHAPE_COLOUR = "0.35"
REF_COLOUR = "tab:green"
OTHER_COLOURS = ("tab:orange", "tab:purple", "tab:brown", "tab:pink")
MAX_POINTS = 3000  # points drawn per cloud; more only hide each other and slow the figure
PLANES = ((0, 1), (0, 2), (1, 2))
DEFAULT_DPI = 100


# -- setup -------------------------------------------------------------------
def pyplot():
    """``matplotlib.pyplot``, with the Agg backend when nothing can show a window."""
    import matplotlib

    headless = not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or os.environ.get("MPLBACKEND"))
    if headless and "ipykernel" not in sys.modules and sys.platform.startswith("linux"):
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig, path, dpi: int = DEFAULT_DPI):
    """Write ``fig`` as a PNG of ``figsize × dpi`` pixels; returns the path."""

    folder = os.path.dirname(os.fspath(path)) or "."
    if not os.path.isdir(folder):
        raise InputError("the output folder does not exist", path=path, hint="create it or choose another --plot")
    fig.savefig(path, dpi=dpi, format="png")
    return path


def _finish(fig, path, dpi):
    if path is not None:
        save(fig, path, dpi)
    return fig


def _legend(ax, **kw):
    """A legend whose scatter markers are big enough to see, whatever the point size in the plot."""
    leg = ax.legend(**kw)
    for h in getattr(leg, "legend_handles", []):
        if hasattr(h, "set_sizes"):
            h.set_sizes([25])
            h.set_alpha(0.9)
    return leg


def _thin(points, max_points=MAX_POINTS, seed=0):
    p = np.asarray(points, dtype=float)
    if len(p) <= max_points:
        return p
    idx = np.random.default_rng(seed).choice(len(p), max_points, replace=False)
    return p[np.sort(idx)]


def _units(cal, raw_unit):
    field_unit = cal.field_unit or ""
    return (raw_unit or "raw units"), field_unit


def _axis_label(name, unit):
    return f"{name} ({unit})" if unit else name


def _sensor_name(cal):
    return {"accel": "accelerometer", "mag": "magnetometer"}.get(cal.sensor, cal.sensor or "sensor")


# -- geometry ------------------------------------------------------------------
def ellipsoid_map(cal):
    """``(centre, L)`` with the fitted ellipsoid ``{b + L u : |u| = 1}`` in raw units (``L = F A⁻¹``)."""
    return np.asarray(cal.offset, dtype=float), cal.field * np.linalg.inv(np.asarray(cal.matrix, dtype=float))


def _sphere_mesh(n_lat=13, n_lon=25):
    lat = np.linspace(-np.pi / 2, np.pi / 2, n_lat)
    lon = np.linspace(0, 2 * np.pi, n_lon)
    lon, lat = np.meshgrid(lon, lat)
    return np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], axis=-1)


def _ellipse_outline(centre, lin, plane, n=200):
    """Outline of the shadow of the ellipsoid ``centre + lin·u`` on the coordinate ``plane``."""
    i, j = plane
    p = lin[[i, j], :]
    w, v = np.linalg.eigh(p @ p.T)
    t = np.linspace(0, 2 * np.pi, n)
    circle = np.stack([np.cos(t), np.sin(t)])
    xy = (v * np.sqrt(np.clip(w, 0, None))) @ circle
    return centre[i] + xy[0], centre[j] + xy[1]


def best_sphere_normalised(raw, field):
    """The raw cloud about its best sphere, scaled so that sphere has radius ``field``: the "before" cloud
    in the calibrated units (what an offset-only correction would give)."""

    centre, radius = sphere_fit(raw)
    return (np.asarray(raw, dtype=float) - centre) * (field / radius)


def _equal_3d(ax, points):
    lo, hi = points.min(axis=0), points.max(axis=0)
    mid, half = 0.5 * (lo + hi), 0.5 * float(np.max(hi - lo)) * 1.05
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))


# -- clouds --------------------------------------------------------------------
def _draw_raw_3d(ax, raw, cal, raw_unit, title):
    pts = _thin(raw)
    centre, lin = ellipsoid_map(cal)
    surf = centre + _sphere_mesh() @ lin.T
    ax.plot_wireframe(surf[..., 0], surf[..., 1], surf[..., 2], color=SHAPE_COLOUR, linewidth=0.5, alpha=0.45,
                      label="fitted ellipsoid")
    ax.scatter(*pts.T, s=3, color=RAW_COLOUR, alpha=0.5, depthshade=False, label=f"raw readings (n = {len(raw)})")
    ax.scatter(*centre, s=60, color="k", marker="+", label="fitted offset b")
    for k, name in enumerate("xyz"):
        getattr(ax, f"set_{name}label")(_axis_label(f"r_{name}", raw_unit), labelpad=2)
    ax.tick_params(labelsize=7, pad=0)
    _equal_3d(ax, np.vstack([pts, surf.reshape(-1, 3)]))
    ax.set_title(title, fontsize=11)
    _legend(ax, loc="upper left", fontsize=7, framealpha=0.8)


def _draw_cal_3d(ax, calibrated, cal, field_unit, title):
    pts = _thin(calibrated)
    surf = cal.field * _sphere_mesh()
    ax.plot_wireframe(surf[..., 0], surf[..., 1], surf[..., 2], color=REF_COLOUR, linewidth=0.5, alpha=0.45,
                      label=f"reference sphere |c| = {cal.field:g}" + (f" {field_unit}" if field_unit else ""))
    ax.scatter(*pts.T, s=3, color=CAL_COLOUR, alpha=0.5, depthshade=False, label="calibrated readings")
    for name in "xyz":
        getattr(ax, f"set_{name}label")(_axis_label(f"c_{name}", field_unit), labelpad=2)
    ax.tick_params(labelsize=7, pad=0)
    _equal_3d(ax, np.vstack([pts, surf.reshape(-1, 3)]))
    ax.set_title(title, fontsize=11)
    _legend(ax, loc="upper left", fontsize=7, framealpha=0.8)


def cloud_3d(raw, cal, *, raw_unit=None, title=None, path=None, figsize=(11, 5.2), dpi=DEFAULT_DPI):
    """The paper's Figs. 2–3: (a) the raw cloud on the fitted ellipsoid, (b) the calibrated cloud on the
    reference sphere ``|c| = F``."""
    plt = pyplot()
    raw = np.asarray(raw, dtype=float)
    ru, fu = _units(cal, raw_unit)
    fig = plt.figure(figsize=figsize)
    ax1 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2, projection="3d")
    q = cal.quality
    _draw_raw_3d(ax1, raw, cal, ru,
                 f"(a) uncalibrated: {q.get('residual_percent_raw', float('nan')):.2f} % about the best sphere")
    _draw_cal_3d(ax2, cal.apply(raw), cal, fu,
                 f"(b) calibrated: 100·std(|c|−F)/F = {q.get('residual_percent', float('nan')):.2f} %")
    fig.suptitle(title or f"{_sensor_name(cal).capitalize()} data cloud, model {cal.model}", fontsize=13)
    fig.subplots_adjust(left=0.02, right=0.98, bottom=0.04, top=0.88, wspace=0.08)
    return _finish(fig, path, dpi)


def _draw_projection(ax, pts, plane, colour, label, unit, prefix, outline=None, outline_label=None,
                     outline_colour=SHAPE_COLOUR, centre=None):
    i, j = plane
    ax.scatter(pts[:, i], pts[:, j], s=2, color=colour, alpha=0.35, label=label, rasterized=True)
    if outline is not None:
        ax.plot(*outline, color=outline_colour, linewidth=1.6, label=outline_label)
    if centre is not None:
        ax.plot(centre[i], centre[j], "k+", markersize=10, label="offset b")
    ax.set_xlabel(_axis_label(f"{prefix}_{'xyz'[i]}", unit))
    ax.set_ylabel(_axis_label(f"{prefix}_{'xyz'[j]}", unit))
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)


def cloud_2d(raw, cal, *, raw_unit=None, title=None, path=None, figsize=(12, 8), dpi=DEFAULT_DPI):
    """xy, xz and yz projections: top row the raw cloud with the outline of the fitted ellipsoid,
    bottom row the calibrated cloud with the reference circle of radius ``F``."""
    plt = pyplot()
    raw = np.asarray(raw, dtype=float)
    ru, fu = _units(cal, raw_unit)
    pts_raw, pts_cal = _thin(raw), _thin(cal.apply(raw))
    centre, lin = ellipsoid_map(cal)
    fig, axes = plt.subplots(2, 3, figsize=figsize)
    for col, plane in enumerate(PLANES):
        _draw_projection(axes[0, col], pts_raw, plane, RAW_COLOUR, "raw readings", ru, "r",
                         _ellipse_outline(centre, lin, plane), "fitted ellipsoid (outline)", centre=centre)
        _draw_projection(axes[1, col], pts_cal, plane, CAL_COLOUR, "calibrated", fu, "c",
                         _ellipse_outline(np.zeros(3), cal.field * np.eye(3), plane),
                         f"reference |c| = {cal.field:g}", REF_COLOUR)
        axes[0, col].set_title(f"raw, {'xyz'[plane[0]]}{'xyz'[plane[1]]} plane", fontsize=11)
        axes[1, col].set_title(f"calibrated, {'xyz'[plane[0]]}{'xyz'[plane[1]]} plane", fontsize=11)
    for row in axes:
        _legend(row[0], loc="best", fontsize=8, framealpha=0.85)
    fig.suptitle(title or f"{_sensor_name(cal).capitalize()} cloud in projection, before and after calibration",
                 fontsize=13)
    fig.tight_layout()
    return _finish(fig, path, dpi)


# -- residuals -------------------------------------------------------------------
def residual_histogram(raw, cal, *, others=None, title=None, path=None, figsize=(8, 4.5), dpi=DEFAULT_DPI,
                       bins=60, ax=None):
    """Histogram of ``|c| − F``: before (the raw cloud about its best sphere, in field units) and after.

    ``others`` maps a label to more calibrated arrays of the same readings (for instance the paper's
    OLS) to compare on the same axes.
    """
    plt = pyplot()
    raw = np.asarray(raw, dtype=float)
    f = cal.field
    fu = cal.field_unit or ""
    series = [("before: raw about its best sphere", best_sphere_normalised(raw, f), RAW_COLOUR, "stepfilled", 0.3)]
    for k, (label, arr) in enumerate((others or {}).items()):
        series.append((label, np.asarray(arr, dtype=float), OTHER_COLOURS[k % len(OTHER_COLOURS)], "step", 1.0))
    series.append((f"after: bayescal ({cal.model})", cal.apply(raw), CAL_COLOUR, "stepfilled", 0.45))
    errs = [np.linalg.norm(c, axis=1) - f for _, c, *_ in series]
    allv = np.concatenate(errs)
    lo, hi = np.percentile(allv, [0.5, 99.5])
    span = max(hi - lo, 1e-12 * f)
    edges = np.linspace(lo - 0.05 * span, hi + 0.05 * span, bins + 1)
    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=figsize)
    else:
        fig = ax.figure
    for (label, _, colour, kind, alpha), e in zip(series, errs):
        pct = 100 * np.std(e) / f
        ax.hist(np.clip(e, edges[0], edges[-1]), bins=edges, histtype=kind, color=colour, alpha=alpha,
                linewidth=1.5, label=f"{label}: std {pct:.2f} % of F")
    ax.axvline(0, color="k", linewidth=0.8)
    ax.set_xlabel(_axis_label("|c| − F", fu))
    ax.set_ylabel("readings per bin")
    ax.set_title(title or f"{_sensor_name(cal).capitalize()}: distance from the reference sphere (F = {f:g}"
                 + (f" {fu})" if fu else ")"), fontsize=11)
    ax.set_ylim(0, ax.get_ylim()[1] * (1.2 + 0.08 * len(series)))  # room for the legend above the peak
    ax.legend(fontsize=8, loc="upper right", framealpha=0.85)
    ax.grid(alpha=0.3)
    if own:
        fig.tight_layout()
        return _finish(fig, path, dpi)
    return fig


# -- intervals ---------------------------------------------------------------------
def parameter_entries(gauge: str) -> list[tuple[str, tuple, str]]:
    """The free parameters to show: ``(key, index, label)`` with key offset / scale / misalignment."""
    out = [("offset", (i,), f"offset b_{ax}") for i, ax in enumerate(AXES)]
    out += [("scale", (i,), f"scale k_{ax}") for i, ax in enumerate(AXES)]
    for i, j in _model.FREE_MISALIGNMENT[gauge]:
        if gauge == "symmetric" and i < j:
            continue
        out.append(("misalignment", (i, j), f"M_{AXES[i]}{AXES[j]}"))
    return out


def posterior_summary(cal) -> dict | None:
    """``cal.posterior`` as ``{key: {"mean", "sd", "hdi_low", "hdi_high"}}`` arrays, or None."""
    post = cal.posterior
    if not isinstance(post, dict):
        return None
    src = post.get("summary", post) if isinstance(post.get("summary"), dict) else post
    out = {}
    for key in ("offset", "scale", "misalignment", "matrix"):
        entry = src.get(key)
        if isinstance(entry, dict) and all(s in entry for s in ("mean", "hdi_low", "hdi_high")):
            out[key] = {s: np.asarray(_nan_none(v), dtype=float) for s, v in entry.items()
                        if s in ("mean", "sd", "hdi_low", "hdi_high")}
    return out or None


def hdi_probability(cal, default: float = 0.94) -> float:
    post = cal.posterior
    if isinstance(post, dict):
        for key in ("hdi_prob", "prob", "ci_prob"):
            v = post.get(key)
            if isinstance(v, (int, float)) and 0 < v < 1:
                return float(v)
    return default


def _nan_none(v):
    if isinstance(v, list):
        return [_nan_none(x) for x in v]
    return np.nan if v is None else v


def intervals(cal, *, truth=None, raw_unit=None, prob=None, title=None, path=None, figsize=None, dpi=DEFAULT_DPI):
    """One small panel per free parameter: the least-squares interval (estimate ± z·se, Laplace) and,
    when the posterior was sampled, its HDI at the same probability; ``truth`` (a dict with offset,
    scale, misalignment, as from :func:`bayescal.sim.sensor.simulate`) marks the true value.

    An undetermined parameter (infinite standard error) is drawn as an arrow across the panel.
    Misalignment terms are shown in degrees (``M_ij`` ≈ the angle in radians for small terms).
    """
    from statistics import NormalDist

    plt = pyplot()
    from matplotlib.ticker import MaxNLocator

    ru, _ = _units(cal, raw_unit)
    post = posterior_summary(cal)
    prob = prob or hdi_probability(cal)
    z = NormalDist().inv_cdf(0.5 + prob / 2)
    entries = parameter_entries(cal.model)
    ncol = 3
    nrow = int(np.ceil(len(entries) / ncol))
    figsize = figsize or (11, 1.9 * nrow + 1.0)
    fig, axes = plt.subplots(nrow, ncol, figsize=figsize, squeeze=False)
    deg = 180 / np.pi
    for ax, (key, idx, label) in zip(axes.flat, entries):
        factor = deg if key == "misalignment" else 1.0
        unit = "deg" if key == "misalignment" else (ru if key == "offset" else f"{ru} per {cal.field_unit or 'F'}")
        est = float(np.asarray(getattr(cal, key))[idx]) * factor
        se = float(np.asarray(cal.uncertainty.get(key, np.full(np.shape(getattr(cal, key)), np.nan)))[idx]) * factor
        rows = [("least squares", est, est - z * se, est + z * se, RAW_COLOUR)]
        if post and key in post:
            p = post[key]
            rows.append(("posterior", float(p["mean"][idx]) * factor, float(p["hdi_low"][idx]) * factor,
                         float(p["hdi_high"][idx]) * factor, CAL_COLOUR))
        finite = [v for r in rows for v in r[1:4] if np.isfinite(v)]
        if truth is not None and key in truth:
            finite.append(float(np.asarray(truth[key])[idx]) * factor)
        lo, hi = (min(finite), max(finite)) if finite else (-1.0, 1.0)
        pad = 0.15 * (hi - lo) or 0.05 * max(abs(lo), 1e-9)
        left, right = lo - pad, hi + pad
        for y, (name, mid, a, b, colour) in enumerate(rows):
            if np.isfinite(a) and np.isfinite(b):
                ax.plot([a, b], [y, y], color=colour, linewidth=3.5, solid_capstyle="butt")
            else:
                ax.annotate("", xy=(right, y), xytext=(left, y),
                            arrowprops=dict(arrowstyle="<->", color=colour, linewidth=2))
                ax.text(0.5 * (left + right), y + 0.22, "undetermined", color=colour, ha="center", fontsize=8)
            ax.plot(mid, y, "o", color="white", markeredgecolor=colour, markersize=6, markeredgewidth=1.5)
        if truth is not None and key in truth:
            ax.axvline(float(np.asarray(truth[key])[idx]) * factor, color="k", linestyle="--", linewidth=1.2)
        ax.set_xlim(left, right)
        ax.set_ylim(-0.7, len(rows) - 0.3)
        ax.set_yticks(range(len(rows)), [r[0] for r in rows], fontsize=9)
        ax.set_title(("misalignment " if key == "misalignment" else "") + label, fontsize=10)
        ax.set_xlabel(unit, fontsize=9)
        ax.tick_params(axis="x", labelsize=8)
        ax.xaxis.set_major_locator(MaxNLocator(5))
        ax.grid(axis="x", alpha=0.3)
    for ax in list(axes.flat)[len(entries):]:
        ax.axis("off")
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=RAW_COLOUR, linewidth=3.5, label=f"least squares ± {z:.2f} se ({prob:.0%})")]
    if post:
        handles.append(Line2D([], [], color=CAL_COLOUR, linewidth=3.5, label=f"posterior {prob:.0%} HDI"))
    if truth is not None:
        handles.append(Line2D([], [], color="k", linestyle="--", label="true value"))
    top = 1 - 0.5 / figsize[1]  # room for the title and the legend, in inches
    fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 1 - 0.38 / figsize[1]), ncol=len(handles),
               fontsize=9, framealpha=0.9)
    fig.suptitle(title or f"{_sensor_name(cal).capitalize()} parameters ({cal.model} model)", fontsize=13,
                 y=1 - 0.05 / figsize[1], va="top")
    fig.tight_layout(rect=(0, 0, 1, top))
    return _finish(fig, path, dpi)


# -- corner ------------------------------------------------------------------------
def corner(cal, *, var_names=None, coords=None, reference=None, title=None, path=None, figsize=(9, 9),
           dpi=DEFAULT_DPI, max_draws=1500):
    """Pair plot of the posterior (arviz's ``plot_pair``) from ``cal.draws``.

    ``var_names`` picks variables of the posterior group (default: all of them), ``coords`` selects along
    their dimensions (``{"axis": ["x", "y"]}``). ``reference`` maps a variable name to values with the
    variable's shape (for instance the true offset) and draws them as lines.
    """

    idata = cal.draws
    if idata is None:
        raise InputError("this calibration holds no posterior samples",
                         hint="fit with samples=N (bayescal.fit(..., samples=2000)); a loaded file keeps only the summary")
    pyplot()
    import arviz_plots

    post = idata["posterior"] if "posterior" in getattr(idata, "children", {}) else idata
    ds = post.to_dataset() if hasattr(post, "to_dataset") else post
    names = list(var_names) if var_names is not None else list(ds.data_vars)
    # thin: a pair plot of 100k draws is slow and no clearer
    ndraw = ds.sizes.get("draw", 0) * ds.sizes.get("chain", 1)
    if ndraw > max_draws and "draw" in ds.dims:
        step = int(np.ceil(ndraw / max_draws))
        ds = ds.isel(draw=slice(None, None, step))
    import arviz_base
    import xarray as xr

    sel = ds[names] if coords is None else ds[names].sel(coords)
    tree = xr.DataTree.from_dict({"posterior": sel})
    panels = int(sum(np.prod([sel[v].sizes[d] for d in sel[v].dims if d not in ("chain", "draw")]) for v in names))
    with arviz_base.rc_context({"plot.max_subplots": max(40, panels * panels)}):
        pc = arviz_plots.plot_pair(tree, backend="matplotlib", marginal_kind="hist",
                                   visuals={"scatter": {"alpha": 0.15, "s": 4}},
                                   figure_kwargs={"figsize": figsize})
    fig = pc.viz["figure"].item()
    if reference:
        _corner_reference(pc, reference, ds)
    grid = pc.viz["plot"].values
    for r in range(grid.shape[0]):
        for c in range(grid.shape[1]):
            ax = grid[r, c]
            if ax is None:
                continue
            ax.tick_params(labelsize=7)
            if c > 0 or r == c:  # inner panels share the first column's scale; a marginal's density has no unit
                ax.tick_params(labelleft=False)
    fig.suptitle(title or f"{_sensor_name(cal).capitalize()} posterior ({cal.model} model): pairs of parameters",
                 fontsize=13)
    return _finish(fig, path, dpi)


def _corner_reference(pc, reference, ds):
    viz = pc.viz
    plots = viz["plot"].values
    rows = viz["row_index"].values

    def value(var, axis_coord):
        if var not in reference:
            return None
        v = np.asarray(reference[var], dtype=float)
        if v.ndim == 0:
            return float(v)
        dims = [d for d in ds[var].dims if d not in ("chain", "draw")]
        if len(dims) == 1 and axis_coord is not None:
            labels = [str(x) for x in ds[var].coords[dims[0]].values]
            if str(axis_coord) in labels:
                return float(v.reshape(-1)[labels.index(str(axis_coord))])
        return None

    ycoord = [c for c in viz.coords if c.endswith("_y") and c != "var_name_y"]
    xcoord = [c for c in viz.coords if c.endswith("_x") and c != "var_name_x"]
    for r in range(len(rows)):
        vy = value(str(viz["var_name_y"].values[r]), viz[ycoord[0]].values[r] if ycoord else None)
        for c in range(plots.shape[1]):
            ax = plots[r, c]
            if ax is None or c > r:  # the upper triangle is blank
                continue
            vx = value(str(viz["var_name_x"].values[c]), viz[xcoord[0]].values[c] if xcoord else None)
            if vx is not None:
                ax.axvline(vx, color="k", linestyle="--", linewidth=1)
            if vy is not None and r != c:
                ax.axhline(vy, color="k", linestyle="--", linewidth=1)


# -- one page for the CLI ----------------------------------------------------------
def summary_figure(raw, cal, *, raw_unit=None, source=None, title=None, path=None, figsize=(15, 9.5), dpi=DEFAULT_DPI):
    """One page: raw cloud on the fitted ellipsoid, calibrated cloud on the reference sphere, the residual
    histogram (top row) and the calibrated cloud in its three projections (bottom row). ``source`` (a file
    name) goes into the title."""
    plt = pyplot()
    raw = np.asarray(raw, dtype=float)
    ru, fu = _units(cal, raw_unit)
    calibrated = cal.apply(raw)
    q = cal.quality
    fig = plt.figure(figsize=figsize)
    ax1 = fig.add_subplot(2, 3, 1, projection="3d")
    ax2 = fig.add_subplot(2, 3, 2, projection="3d")
    ax3 = fig.add_subplot(2, 3, 3)
    _draw_raw_3d(ax1, raw, cal, ru, f"raw: {q.get('residual_percent_raw', float('nan')):.2f} % about best sphere")
    _draw_cal_3d(ax2, calibrated, cal, fu, f"calibrated: {q.get('residual_percent', float('nan')):.2f} % residual")
    residual_histogram(raw, cal, ax=ax3, title="|c| − F, before and after")
    pts = _thin(calibrated)
    for col, plane in enumerate(PLANES):
        ax = fig.add_subplot(2, 3, 4 + col)
        _draw_projection(ax, pts, plane, CAL_COLOUR, "calibrated", fu, "c",
                         _ellipse_outline(np.zeros(3), cal.field * np.eye(3), plane),
                         f"|c| = {cal.field:g}", REF_COLOUR)
        ax.set_title(f"calibrated, {'xyz'[plane[0]]}{'xyz'[plane[1]]} plane", fontsize=11)
        if col == 0:
            _legend(ax, fontsize=8, loc="best")
    verdict = "converged" if cal.converged else "NOT converged"
    if cal.undetermined:
        verdict += "; undetermined: " + ", ".join(cal.undetermined)
    head = f"bayescal fit {source}" if source else "bayescal"
    fig.suptitle(title or f"{head}: {_sensor_name(cal)}, model {cal.model}, n = {cal.n}, {verdict}", fontsize=13)
    fig.subplots_adjust(left=0.05, right=0.98, bottom=0.06, top=0.91, wspace=0.28, hspace=0.3)
    return _finish(fig, path, dpi)


def pair_summary_figure(accel, mag, cal, *, accel_unit=None, mag_unit=None, source=None, title=None, path=None,
                        figsize=(15, 9.5), dpi=DEFAULT_DPI):
    """One page for a pair calibration (``bayescal fit FILE --sensor both``, :func:`bayescal.pair.joint.fit_pair`):
    a row per sensor with its raw cloud on the fitted ellipsoid, the calibrated cloud on the reference sphere
    and the residual histogram; the title gives the alignment (rotation, dip)."""

    plt = pyplot()
    acc, al = cal.accel, cal.alignment
    fig = plt.figure(figsize=figsize)
    for row, (raw, c, unit) in enumerate(((accel, acc, accel_unit), (mag, cal.mag, mag_unit))):
        raw = np.asarray(raw, dtype=float)
        ru, fu = _units(c, unit)
        q = c.quality
        name = _sensor_name(c)
        ax1 = fig.add_subplot(2, 3, 3 * row + 1, projection="3d")
        ax2 = fig.add_subplot(2, 3, 3 * row + 2, projection="3d")
        ax3 = fig.add_subplot(2, 3, 3 * row + 3)
        _draw_raw_3d(ax1, raw, c, ru, f"{name}, raw: {q.get('residual_percent_raw', float('nan')):.2f} % about best sphere")
        _draw_cal_3d(ax2, c.apply(raw), c, fu, f"{name}, calibrated: {q.get('residual_percent', float('nan')):.2f} %")
        residual_histogram(raw, c, ax=ax3, title=f"{name}: |c| − F, before and after")
    head = f"bayescal fit {source}" if source else "bayescal"
    flags = [*(f"accel {u}" for u in acc.undetermined), *(f"mag {u}" for u in cal.mag.undetermined),
             *(["rotation partly undetermined"] if al.undetermined else [])]
    fig.suptitle(title or f"{head}: accelerometer + magnetometer; rotation {al.angle_deg:.2f}°, dip "
                 f"{al.dip_deg:.2f} ± {al.dip_sd_deg:.2f}°" + ("; undetermined: " + ", ".join(flags) if flags else ""),
                 fontsize=12)
    fig.subplots_adjust(left=0.03, right=0.98, bottom=0.06, top=0.91, wspace=0.2, hspace=0.3)
    return _finish(fig, path, dpi)
