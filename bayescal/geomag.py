"""Field references: the World Magnetic Model (via ``pygeomag``) and WGS-84 normal gravity.

:func:`magnetic_field` gives the geomagnetic field at a place and date from the
WMM edition whose five-year span covers the date; :func:`normal_gravity` the
magnitude of WGS-84 normal gravity at a latitude and height. Both take the
height in **metres** (pygeomag itself wants kilometres; the conversion is done
here, in one place).

Editions shipped with pygeomag 1.1 and used here (each valid for
``[epoch, epoch + 5)``; at a boundary the newer edition wins):

==========  ===============  ==================================================
edition     span             note
==========  ===============  ==================================================
WMM-2010    2010.0 – 2015.0
WMM-2015v2  2015.0 – 2020.0  the out-of-cycle release that replaced WMM-2015
WMM-2020    2020.0 – 2025.0
WMM-2025    2025.0 – 2030.0
==========  ===============  ==================================================

A date outside every span is refused with an :class:`~bayescal.errors.InputError`
(the model's secular variation is not meant to be extrapolated).
"""

from __future__ import annotations

import datetime as _dt
import math
import numbers

from bayescal.errors import InputError

# (pygeomag coefficients file, epoch); searched newest first.
EDITIONS = (
    ("wmm/WMM_2025.COF", 2025.0),
    ("wmm/WMM_2020.COF", 2020.0),
    ("wmm/WMM_2015v2.COF", 2015.0),
    ("wmm/WMM_2010.COF", 2010.0),
)
LIFESPAN_YEARS = 5.0

# WGS-84 defining and derived constants (NIMA TR8350.2, 3rd ed., tables 3.1–3.3).
WGS84_A = 6378137.0  # semi-major axis, m
WGS84_F = 1.0 / 298.257223563  # flattening
WGS84_GE = 9.7803253359  # normal gravity at the equator, m/s²
WGS84_GP = 9.8321849378  # normal gravity at the poles, m/s²
WGS84_K = 0.00193185265241  # Somigliana constant (b·γp)/(a·γe) − 1
WGS84_E2 = 0.00669437999013  # first eccentricity squared
WGS84_M = 0.00344978650684  # ω² a² b / GM
STANDARD_GRAVITY = 9.80665  # 1 g, m/s²

_GEOMAG_CACHE: dict = {}


def decimal_year(date) -> float:
    """``date`` as a decimal year: a ``datetime.date``/``datetime``, ``"YYYY-MM-DD"``, or a number (already a year)."""
    if isinstance(date, bool):
        raise InputError(f"date {date!r} is not a date", hint="give YYYY-MM-DD")
    if isinstance(date, numbers.Real):
        y = float(date)
        if not math.isfinite(y):
            raise InputError(f"date {date!r} is not a date", hint="give YYYY-MM-DD")
        return y
    if isinstance(date, str):
        try:
            date = _dt.date.fromisoformat(date.strip())
        except ValueError:
            raise InputError(f"date {date!r} is not a date", hint="give it as YYYY-MM-DD, e.g. 2025-06-30") from None
    if isinstance(date, _dt.datetime):
        date = date.date()
    if not isinstance(date, _dt.date):
        raise InputError(f"date {date!r} is not a date", hint="give YYYY-MM-DD")
    start = _dt.date(date.year, 1, 1)
    days_in_year = (_dt.date(date.year + 1, 1, 1) - start).days
    return date.year + (date - start).days / days_in_year


def edition_for(year: float) -> tuple[str, float]:
    """The ``(coefficients file, epoch)`` of the newest edition whose span covers ``year``."""
    for cof, epoch in EDITIONS:
        if epoch <= year < epoch + LIFESPAN_YEARS:
            return cof, epoch
    lo = min(e for _, e in EDITIONS)
    hi = max(e for _, e in EDITIONS) + LIFESPAN_YEARS
    raise InputError(
        f"date {year:.3f} is outside every World Magnetic Model edition available ({lo:.0f}.0 to {hi:.0f}.0)",
        hint="give a date inside that range, or pass the field strength with --field instead of a location",
    )


def _geomag(cof: str):
    if cof not in _GEOMAG_CACHE:
        from pygeomag import GeoMag

        _GEOMAG_CACHE[cof] = GeoMag(coefficients_file=cof)
    return _GEOMAG_CACHE[cof]


def _number(name, v) -> float:
    if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
        raise InputError(f"{name} {v!r} is not a number")
    return float(v)


def _check_location(lat, lon, alt_m) -> tuple[float, float, float]:
    lat, lon, alt_m = _number("latitude", lat), _number("longitude", lon), _number("altitude", alt_m)
    if not -90.0 <= lat <= 90.0:
        raise InputError(f"latitude {lat} is outside -90..90 degrees", hint="give --lat in decimal degrees, north positive")
    if not -180.0 <= lon <= 360.0:
        raise InputError(f"longitude {lon} is outside -180..360 degrees", hint="give --lon in decimal degrees, east positive")
    if not -1000.0 <= alt_m <= 850000.0:
        raise InputError(
            f"altitude {alt_m} m is outside the model's range (-1000 m to 850 km)",
            hint="--alt is in metres above the WGS-84 ellipsoid (or mean sea level)",
        )
    return lat, lon, alt_m


def magnetic_field(lat: float, lon: float, alt_m: float = 0.0, date=None, high_resolution: bool = False) -> dict:
    """The main geomagnetic field at geodetic ``lat``, ``lon`` (degrees), height ``alt_m`` (metres) on ``date``.

    ``date``: ``datetime.date``, ``"YYYY-MM-DD"`` or a decimal year; ``None`` is today.
    Returns a dict: ``total_uT``, ``inclination_deg`` (dip, positive down),
    ``declination_deg`` (east positive), ``horizontal_uT``, ``north``, ``east``,
    ``down`` (µT), ``edition`` (e.g. ``"WMM-2025"``), ``decimal_year``, the model's
    global uncertainty (``total_sd_uT``, ``inclination_sd_deg``,
    ``declination_sd_deg``; ``None`` where pygeomag has no error model for the
    edition) and ``warning`` (``None``, or a sentence when the horizontal field is
    weak enough for compass headings to be unreliable).
    """
    lat, lon, alt_m = _check_location(lat, lon, alt_m)
    year = decimal_year(_dt.date.today() if date is None else date)
    cof, epoch = edition_for(year)
    if high_resolution:
        if epoch != 2025.0:
            raise InputError("the high-resolution model exists only for 2025.0 to 2030.0", hint="drop high_resolution")
        from pygeomag import GeoMag

        key = "HR2025"
        if key not in _GEOMAG_CACHE:
            _GEOMAG_CACHE[key] = GeoMag(coefficients_file="wmm/WMMHR_2025.COF", high_resolution=True)
        gm = _GEOMAG_CACHE[key]
    else:
        gm = _geomag(cof)
    lon180 = ((lon + 180.0) % 360.0) - 180.0
    r = gm.calculate(glat=lat, glon=lon180, alt=alt_m / 1000.0, time=year)  # pygeomag: altitude in km
    try:
        u = r.calculate_uncertainty()
        unc = {"total_sd_uT": u.f / 1000.0, "inclination_sd_deg": u.i, "declination_sd_deg": u.d}
    except (ValueError, ZeroDivisionError):
        unc = {"total_sd_uT": None, "inclination_sd_deg": None, "declination_sd_deg": None}
    warning = None
    if r.in_blackout_zone:
        warning = f"horizontal field {r.h / 1000:.1f} µT < 2 µT (blackout zone near a magnetic pole): compass headings are unreliable here"
    elif r.in_caution_zone:
        warning = f"horizontal field {r.h / 1000:.1f} µT < 6 µT (caution zone near a magnetic pole): compass headings have large errors here"
    return {
        "total_uT": r.f / 1000.0,
        "inclination_deg": r.i,
        "declination_deg": r.d,
        "horizontal_uT": r.h / 1000.0,
        "north": r.x / 1000.0,
        "east": r.y / 1000.0,
        "down": r.z / 1000.0,
        "edition": gm.model,
        "decimal_year": year,
        **unc,
        "warning": warning,
    }


def normal_gravity(lat_deg: float, h_m: float = 0.0) -> float:
    """WGS-84 normal gravity in m/s² at geodetic latitude ``lat_deg`` and ellipsoidal height ``h_m`` (metres).

    Somigliana's closed formula on the ellipsoid, then the second-order free-air
    correction of NIMA TR8350.2 (eq. 4-3), good to a few µGal below 20 km.
    """
    lat_deg, h_m = _number("latitude", lat_deg), _number("height", h_m)
    if not -90 <= lat_deg <= 90:
        raise InputError(f"latitude {lat_deg!r} is outside -90..90 degrees")
    if not -1000 <= h_m <= 100000:
        raise InputError(f"height {h_m!r} m is outside -1000 m..100 km", hint="heights are in metres")
    s2 = math.sin(math.radians(lat_deg)) ** 2
    g0 = WGS84_GE * (1.0 + WGS84_K * s2) / math.sqrt(1.0 - WGS84_E2 * s2)
    a = WGS84_A
    return g0 * (1.0 - 2.0 / a * (1.0 + WGS84_F + WGS84_M - 2.0 * WGS84_F * s2) * h_m + 3.0 / a**2 * h_m**2)


def references(location: dict | None) -> dict | None:
    """``{"location", "model", "gravity_m_s2"}`` for ``location = {lat, lon, alt_m, date}``, or None."""
    if not location:
        return None
    missing = [k for k in ("lat", "lon") if location.get(k) is None]
    if missing:
        raise InputError(f"a location needs --lat and --lon (missing {' and '.join('--' + k for k in missing)})")
    alt = float(location.get("alt_m") or 0.0)
    wmm = magnetic_field(location["lat"], location["lon"], alt, location.get("date"))
    return {
        "location": {"lat": float(location["lat"]), "lon": float(location["lon"]), "alt_m": alt,
                     "date": None if location.get("date") is None else str(location.get("date"))},
        "model": wmm,
        "gravity_m_s2": normal_gravity(float(location["lat"]), alt),
    }
