"""``bayescal.fit(..., temperature=T)`` and the offset slopes' posterior (bayescal.fitting.temperature_posterior)."""

from __future__ import annotations

import json

import numpy as np
import pytest

import bayescal
from bayescal.cli.main import main
from bayescal.errors import InputError
from bayescal.fitting.entry import fit_with_temperature
from bayescal.fitting.sensor import fit as fit_sensor
from bayescal.fitting.temperature import solve_slopes
from bayescal.fitting.temperature_posterior import sample_slopes
from bayescal.sim.sensor import simulate
from bayescal.sim.temperature import warm


def _session(sensor, seed, slope, lo=20.0, hi=45.0, n=3000):
    return warm(simulate(sensor, n=n, noise=0.01, seed=seed), lo, hi, slope, seed=seed)


def test_bayescal_fit_takes_the_temperature():
    w = _session("mag", 2, 0.002)
    cal = bayescal.fit(w.readings, sensor="mag", temperature=w.temperature)
    same = fit_with_temperature(w.readings, w.temperature, sensor="mag")
    assert cal.temperature == same.temperature and np.array_equal(cal.offset, same.offset)
    assert cal.temperature["significant"] and cal.temperature["applied"]
    kelvin = bayescal.fit(w.readings, sensor="mag", temperature=w.temperature + 273.15)  # K: recognised by its size
    assert abs(kelvin.temperature["reference_c"] - cal.temperature["reference_c"]) < 1e-9
    np.testing.assert_allclose(kelvin.temperature["offset_slope"], cal.temperature["offset_slope"], rtol=1e-8)
    plain = bayescal.fit(w.readings, sensor="mag")  # without temperature=: the plain fit, no section
    assert plain.temperature is None and np.array_equal(plain.offset, fit_sensor(w.readings, sensor="mag").offset)
    with pytest.raises(InputError, match="2999 temperatures for 3000 readings"):
        bayescal.fit(w.readings, sensor="mag", temperature=w.temperature[1:])
    with pytest.raises(ValueError, match="temperature_model needs temperature="):
        bayescal.fit(w.readings, sensor="mag", temperature_model="quadratic")
    with pytest.raises(InputError, match="unknown temperature model 'cubic'"):
        bayescal.fit(w.readings, sensor="mag", temperature=w.temperature, temperature_model="cubic")


@pytest.mark.slow  # a statistic of a sampled chain (CI runs it: make test-slow)
def test_the_slopes_posterior_agrees_with_laplace_and_decides_significance():
    w = _session("mag", 2, 0.002)
    cal = bayescal.fit(w.readings, sensor="mag", temperature=w.temperature, samples=1000, seed=1)
    t = cal.temperature
    post = t["posterior"]["offset_slope"]
    assert t["decided_by"] == "posterior" and t["significant"] and t["applied"]
    assert t["posterior"]["test"]["p_value"] < 1e-6 and t["test"]["p_value"] < 1e-6  # both tests agree here
    mean, sd = np.array(post["mean"]), np.array(post["sd"])
    laplace = np.array(t["uncertainty"]["offset_slope"])
    assert np.all(np.abs(sd / laplace - 1) < 0.15), sd / laplace  # measured 0.98-1.03 (radial model, n = 3000)
    assert np.all(np.abs(mean - np.array(t["offset_slope"])) < 0.2 * laplace)  # the mode and the mean agree
    assert np.all(np.abs(mean - w.truth["offset_slope"]) < 4 * sd)
    assert all(post["hdi_excludes_zero"]) and max(post["r_hat"]) < 1.02 and min(post["ess_bulk"]) > 300
    assert cal.posterior is not None and cal.posterior.get("sampled", True)  # the calibration's own posterior too
    assert cal.draws is not None and np.all(np.abs(cal.offset - w.truth["offset"]) < 4 * cal.uncertainty["offset"])


def test_a_drift_free_twin_is_not_called_significant_by_the_posterior():
    w = _session("accel", 3, 0.0)
    cal = bayescal.fit(w.readings, sensor="accel", temperature=w.temperature, samples=600, seed=2, compare=False)
    t = cal.temperature
    assert t["decided_by"] == "posterior" and not t["significant"] and not t["applied"]
    assert t["posterior"]["test"]["p_value"] > 0.01
    e = t["posterior"]["offset_slope"]
    assert np.all(np.abs(np.array(e["mean"]) / np.array(e["sd"])) < 3)


def test_undetermined_slopes_are_not_sampled():
    w = _session("accel", 4, 0.002, lo=24.5, hi=25.5)
    t = bayescal.fit(w.readings, sensor="accel", temperature=w.temperature, samples=200, compare=False).temperature
    assert t["posterior"] == {"sampled": False, "reason": "the slopes are undetermined"}
    assert not t["significant"] and "decided_by" not in t


@pytest.mark.slow
def test_the_slopes_hdi_covers_the_truth_at_its_level_over_seeds():
    """12 warming accelerometers: 36 slope intervals (94 % HDI) against the truth (33 of 36 cover; over 20
    seeds, measured once, 56 of 60 covered, the posterior sd was 0.98-1.29 times the Laplace one, mean 1.03, and
    every drift was called significant by both tests; on 20 drift-free magnetometers 55 of 60 covered, and
    neither test called any significant)."""
    cover, called = 0, 0
    for seed in range(200, 212):
        w = _session("accel", seed, 0.002)
        cal = fit_sensor(w.readings, sensor="accel")
        section, fit = solve_slopes(w.readings, w.temperature, cal)
        post, _ = sample_slopes(fit, 1000, seed=seed)
        e = post["offset_slope"]
        cover += sum(lo <= x <= hi for lo, hi, x in zip(e["hdi_low"], e["hdi_high"], w.truth["offset_slope"]))
        called += post["test"]["significant"]
    assert cover >= 30, cover  # binomial(36, 0.94): mean 33.8, sd 1.4; below 30 has probability < 1 %
    assert called == 12


def test_the_cli_samples_the_slopes(tmp_path, capsys):
    session, path = tmp_path / "warm.csv", tmp_path / "warm.json"
    assert main(["simulate", "--sensor", "mag", "--n", "2000", "--warm-up", "20:45", "--seed", "6",
                 "--out", str(session)]) == 0
    assert main(["fit", str(session), "--samples", "400", "--quiet", "--out", str(path)]) == 0
    out = capsys.readouterr().out
    assert "slopes' posterior (94 % HDI)" in out and "posterior test" in out and "the drift is significant" in out
    t = json.loads(path.read_text())["temperature"]
    assert t["decided_by"] == "posterior" and t["posterior"]["test"]["kind"].startswith("posterior")
    assert len(t["posterior"]["offset_slope"]["hdi_low"]) == 3 and t["posterior"]["sampler"] == "emcee"
    assert bayescal.load(path).temperature == t


@pytest.mark.slow  # a statistic of a sampled chain (CI runs it: make test-slow)
def test_a_chain_that_did_not_mix_leaves_the_decision_to_the_likelihood_ratio():
    """A band of directions (a board kept level): the flat prior lets θ wander along the weak directions, and
    200 steps do not mix (measured at 2000 steps: r_hat 1.3-1.4, posterior sd 1.5-1.9 times the Laplace one)."""
    w = warm(simulate("mag", n=3000, noise=0.01, seed=7, coverage="band"), 20.0, 45.0, 0.002, seed=7)
    cal = fit_sensor(w.readings, sensor="mag")
    section, fit = solve_slopes(w.readings, w.temperature, cal)
    post, _ = sample_slopes(fit, 200, seed=1)
    assert not post["test"]["used"] and "did not mix" in post["test"]["why_not"]
    full = bayescal.fit(w.readings, sensor="mag", temperature=w.temperature, samples=200, compare=False, seed=1)
    t = full.temperature
    assert t["decided_by"] == "likelihood ratio" and t["significant"] == (t["test"]["p_value"] < 0.01)
    assert "did not mix" in full.summary()
