"""The field references: WMM via pygeomag against the official test values, WGS-84 normal gravity."""

import datetime as dt

import pytest

from bayescal.errors import InputError
from bayescal.geomag import decimal_year, edition_for, magnetic_field, normal_gravity

# WMM2025 test values as published by NOAA NCEI / BGS with the model (WMM2025_TEST_VALUES.txt,
# December 2024): decimal year, height above the WGS-84 ellipsoid (km), geodetic lat, lon (deg),
# X, Y, Z, H, F (nT), inclination, declination (deg). Printed to 0.1 nT and 0.01 deg.
WMM2025_TEST_VALUES = """
2025.0   0.0  80.0   0.0   6521.6    145.9   54791.5   6523.2  55178.5  83.21   1.28
2025.0   0.0   0.0 120.0  39677.8   -109.6  -10580.2  39677.9  41064.3 -14.93  -0.16
2025.0   0.0 -80.0 240.0   6117.5  15751.9  -52022.5  16898.1  54698.2 -72.00  68.78
2025.0 100.0  80.0   0.0   6216.0     92.4   52598.8   6216.7  52964.9  83.26   0.85
2025.0 100.0   0.0 120.0  37688.6    -96.2  -10152.1  37688.7  39032.1 -15.08  -0.15
2025.0 100.0 -80.0 240.0   5907.6  14780.3  -49540.7  15917.1  52035.0 -72.19  68.21
2027.5   0.0  80.0   0.0   6500.8    294.5   54869.4   6507.5  55253.9  83.24   2.59
2027.5   0.0   0.0 120.0  39701.6   -167.4  -10381.8  39702.0  41036.9 -14.65  -0.24
2027.5   0.0 -80.0 240.0   6200.7  15730.3  -51783.7  16908.3  54474.2 -71.92  68.49
2027.5 100.0  80.0   0.0   6196.7    233.8   52670.5   6201.1  53034.3  83.29   2.16
2027.5 100.0   0.0 120.0  37711.5   -148.7   -9969.8  37711.8  39007.4  -14.81  -0.23
2027.5 100.0 -80.0 240.0   5984.0  14760.1  -49317.7  15927.0  51825.7 -72.10  67.93
"""

# A few rows of the WMM2020 test values (WMM2020_TEST_VALUES.txt, December 2019):
# year, height (km), lat, lon, declination, inclination (deg), H, X, Y, Z, F (nT).
WMM2020_TEST_VALUES = """
2020.0  65  43   93   0.71  63.87  24377.2  24375.3    303.2  49691.4  55348.7
2022.0  44  22  174   6.56  31.91  28859.7  28671.0   3294.9  17967.2  33995.6
2024.5  77 -18  138   4.63 -47.71  31825.9  31722.0   2569.6 -34986.2  47296.1
"""

# Half a unit in the last printed digit, with a hair for floating point.
TOL_NT = 0.05 + 1e-6
TOL_DEG = 0.005 + 1e-6


def _rows(text):
    return [[float(v) for v in line.split()] for line in text.strip().splitlines()]


@pytest.mark.parametrize("row", _rows(WMM2025_TEST_VALUES))
def test_wmm2025_official_test_values(row):
    year, h_km, lat, lon, x, y, z, h, f, inc, dec = row
    r = magnetic_field(lat, lon, h_km * 1000.0, year)  # our altitude is in metres
    assert r["edition"] == "WMM-2025"
    got_nt = [1000 * r[k] for k in ("north", "east", "down", "horizontal_uT", "total_uT")]
    for g, e in zip(got_nt, (x, y, z, h, f)):
        assert abs(g - e) <= TOL_NT, (g, e)
    assert abs(r["inclination_deg"] - inc) <= TOL_DEG
    assert abs(r["declination_deg"] - dec) <= TOL_DEG


@pytest.mark.parametrize("row", _rows(WMM2020_TEST_VALUES))
def test_wmm2020_chosen_for_its_dates(row):
    year, h_km, lat, lon, dec, inc, h, x, y, z, f = row
    r = magnetic_field(lat, lon, h_km * 1000.0, year)
    assert r["edition"] == "WMM-2020"
    for g, e in zip([1000 * r[k] for k in ("north", "east", "down", "total_uT")], (x, y, z, f)):
        assert abs(g - e) <= TOL_NT
    assert abs(r["inclination_deg"] - inc) <= TOL_DEG
    assert abs(r["declination_deg"] - dec) <= TOL_DEG


@pytest.mark.parametrize(
    "date, edition",
    [
        ("2012-03-01", "WMM-2010"),
        ("2018-06-30", "WMM-2015v2"),
        (dt.date(2019, 12, 31), "WMM-2015v2"),
        ("2020-01-01", "WMM-2020"),
        ("2024-12-31", "WMM-2020"),
        ("2025-01-01", "WMM-2025"),
        (dt.datetime(2029, 12, 31, 23, 0), "WMM-2025"),
    ],
)
def test_edition_chosen_by_date(date, edition):
    assert magnetic_field(50.0, 10.0, 300.0, date)["edition"] == edition


def test_editions_differ_across_a_boundary():
    # The same place a day apart across 2025.0 comes from two editions; both are close
    # (the models agree to well under a degree) but not identical.
    a = magnetic_field(50.0, 10.0, 0.0, "2024-12-31")
    b = magnetic_field(50.0, 10.0, 0.0, "2025-01-01")
    assert (a["edition"], b["edition"]) == ("WMM-2020", "WMM-2025")
    assert a["inclination_deg"] != b["inclination_deg"]
    assert abs(a["inclination_deg"] - b["inclination_deg"]) < 0.5


@pytest.mark.parametrize("date", ["2009-12-31", "2030-01-01", "1995-05-05", 2031.2])
def test_date_outside_every_edition_is_refused(date):
    with pytest.raises(InputError, match="outside every World Magnetic Model edition"):
        magnetic_field(50.0, 10.0, 0.0, date)


def test_altitude_is_metres():
    # 100 km given as metres matches the 100 km row; given as "100" it is 100 m, near the ground row.
    r_100km = magnetic_field(80.0, 0.0, 100000.0, 2025.0)
    r_100m = magnetic_field(80.0, 0.0, 100.0, 2025.0)
    assert abs(1000 * r_100km["total_uT"] - 52964.9) <= TOL_NT
    assert abs(1000 * r_100m["total_uT"] - 55178.5) < 20.0


def test_bad_inputs_are_input_errors():
    with pytest.raises(InputError, match="latitude"):
        magnetic_field(91.0, 0.0, 0.0, "2025-06-01")
    with pytest.raises(InputError, match="altitude"):
        magnetic_field(10.0, 0.0, 900e3, "2025-06-01")
    with pytest.raises(InputError, match="YYYY-MM-DD"):
        magnetic_field(10.0, 0.0, 0.0, "June 2025")


def test_result_fields_are_consistent():
    r = magnetic_field(47.6205, -122.3493, 0.0, "2025-04-02")
    assert r["north"] ** 2 + r["east"] ** 2 == pytest.approx(r["horizontal_uT"] ** 2, rel=1e-12)
    assert r["horizontal_uT"] ** 2 + r["down"] ** 2 == pytest.approx(r["total_uT"] ** 2, rel=1e-12)
    assert r["inclination_sd_deg"] == pytest.approx(0.20)
    assert 14.0 < r["declination_deg"] < 16.0 and r["warning"] is None
    assert magnetic_field(89.0, 0.0, 0.0, "2025-04-02")["warning"] is not None


def test_decimal_year():
    assert decimal_year("2024-07-02") == pytest.approx(2024 + 183 / 366)
    assert decimal_year(dt.date(2025, 1, 1)) == 2025.0
    assert edition_for(2025.0)[1] == 2025.0


def test_normal_gravity_equator_and_poles():
    assert normal_gravity(0.0, 0.0) == pytest.approx(9.7803253359, abs=1e-10)
    assert normal_gravity(90.0, 0.0) == pytest.approx(9.8321849378, abs=1e-9)
    assert normal_gravity(-90.0, 0.0) == pytest.approx(9.8321849378, abs=1e-9)


def test_normal_gravity_latitude_and_height():
    # 45°: the same closed formula with GRS80's constants gives the published 9.806199203 m/s²;
    # WGS-84's (rounded) constants give 1.434 µm/s² less, 9.8061977694 m/s².
    # Free air near 45°: -3.085 µm/s² per metre (the textbook 0.3086 mGal/m is a global mean).
    g45 = normal_gravity(45.0, 0.0)
    assert g45 == pytest.approx(9.8061977694, abs=1e-9)
    assert (normal_gravity(45.0, 1000.0) - g45) / 1000.0 == pytest.approx(-3.085e-6, rel=1e-3)
    with pytest.raises(InputError):
        normal_gravity(45.0, 2e5)
