"""Traced programs kept between runs (``bayescal.runtime.traced_once``) give the same calibration as tracing.

Each ``bayescal fit`` here is a fresh process with its own cache folder, as a user's runs are.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

import bayescal
from bayescal import runtime
from bayescal.sim.sensor import simulate


def _fit(path, cache) -> dict:
    env = {**os.environ, "BAYESCAL_CACHE_DIR": str(cache)}
    out = subprocess.run([sys.executable, "-m", "bayescal.cli.main", "fit", str(path), "--json"], env=env,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def _session(folder, sensor, n, seed):
    s = simulate(sensor, n=n, noise=0.01, seed=seed, noise_in="raw")
    path = folder / f"{sensor}.csv"
    header = "ax,ay,az" if sensor == "accel" else "mx,my,mz"
    np.savetxt(path, s.readings, delimiter=",", header=header, comments="", fmt="%.6f")
    return path


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    """One cold ``bayescal fit`` of 1 500 accelerometer readings with a cache folder of its own: ``(file, cache,
    its output)``. Each test works on a copy of that cache (:func:`_cache_copy`), so the cold compile is paid once
    a worker, not once a test."""
    folder = tmp_path_factory.mktemp("first-run")
    path = _session(folder, "accel", 1500, 3)
    cache = folder / "cache"
    return path, cache, _fit(path, cache)


def _cache_copy(first_run, tmp_path):
    path, cache, first = first_run
    copy = tmp_path / "cache"
    shutil.copytree(cache, copy)
    return path, copy, first


def test_saved_programs_are_reused_and_agree_with_tracing(first_run, tmp_path):
    path, cache, first = _cache_copy(first_run, tmp_path)
    saved = sorted(p.name for p in (cache / "traced").iterdir())
    assert {name.split("-")[0] for name in saved} >= {"solve_map", "vgh_rows", "prior_terms", "batch"}
    stamps = {p.name: p.stat().st_mtime_ns for p in (cache / "traced").iterdir()}
    second = _fit(path, cache)  # loads them: nothing is written again
    assert {p.name: p.stat().st_mtime_ns for p in (cache / "traced").iterdir()} == stamps
    runtime.disable_compilation_cache()  # traced here (the next test turns the run's cache on again)
    plain = bayescal.fit(np.loadtxt(path, delimiter=",", skiprows=1), sensor="accel")
    for doc in (first, second):
        np.testing.assert_array_equal(doc["offset"], plain.offset)
        np.testing.assert_array_equal(doc["matrix"], plain.matrix)
        np.testing.assert_array_equal(doc["uncertainty"]["offset"], plain.uncertainty["offset"])


def test_a_damaged_saved_program_is_made_again(first_run, tmp_path):
    """The MAP solve's saved programs damaged (one path for every program: compiling all of them again cost this
    test 12 s more): the fit makes them again, the others are loaded as they are."""
    path, cache, first = _cache_copy(first_run, tmp_path)
    damaged = sorted((cache / "traced").glob("solve_map-*"))
    assert damaged
    for p in damaged:
        p.write_bytes(b"not a program")
    stamps = {p.name: p.stat().st_mtime_ns for p in (cache / "traced").iterdir() if p not in damaged}
    again = _fit(path, cache)
    np.testing.assert_array_equal(again["offset"], first["offset"])
    assert all(p.read_bytes() != b"not a program" for p in damaged)
    assert {p.name: p.stat().st_mtime_ns for p in (cache / "traced").iterdir() if p not in damaged} == stamps


def test_a_program_already_in_jaxs_cache_is_saved_whole(first_run, tmp_path):
    """The executables are compiled afresh, not taken from jax's persistent cache: one taken from it and
    serialised again lacks kernels, and the next process failed ("Function ... not found")."""
    path, cache, first = _cache_copy(first_run, tmp_path)
    for p in (cache / "traced").glob("*.xla"):  # jax's own cache keeps every program; ours is gone
        p.unlink()
    second = _fit(path, cache)  # compiles again, with jax's cache holding each program
    third = _fit(path, cache)  # loads what the second saved
    saved = [p for p in (cache / "traced").iterdir() if p.is_file()]  # (and the folder of preload's manifests)
    assert saved and [p.suffix for p in saved] == [".xla"] * len(saved)
    for doc in (second, third):
        np.testing.assert_array_equal(doc["offset"], first["offset"])
        np.testing.assert_array_equal(doc["matrix"], first["matrix"])


def test_a_saved_program_that_cannot_run_is_traced_and_made_again(first_run, tmp_path):
    """Two saved programs swapped (each readable, neither for the arguments it is called with): the fit traces
    them, gives the same numbers, and saves them again."""
    path, cache, first = _cache_copy(first_run, tmp_path)
    batch = sorted((cache / "traced").glob("batch-*"))
    assert len(batch) == 2  # the starts' and the PSIS check's shapes
    a, b = (p.read_bytes() for p in batch)
    batch[0].write_bytes(b)
    batch[1].write_bytes(a)
    again = _fit(path, cache)
    np.testing.assert_array_equal(again["offset"], first["offset"])
    np.testing.assert_array_equal(again["uncertainty"]["offset"], first["uncertainty"]["offset"])
    assert batch[0].read_bytes() != b and batch[1].read_bytes() != a  # made again, each for its own shapes
    stamps = [p.stat().st_mtime_ns for p in batch]
    third = _fit(path, cache)  # and loaded as they are
    assert [p.stat().st_mtime_ns for p in batch] == stamps
    np.testing.assert_array_equal(third["offset"], first["offset"])


def _manifests(cache) -> list:
    return sorted((cache / "traced" / runtime.MANIFESTS).glob("*.json"))


def test_the_next_run_loads_its_programs_on_a_thread_beside_its_imports(first_run, tmp_path, monkeypatch, capsys):
    """The first run wrote its manifest, naming the programs it loaded or saved; the next run of the same command
    loads every one of them on the preload thread (none on the main one) and gives the same calibration."""
    import threading

    from bayescal.cli.main import main

    path, cache, first = _cache_copy(first_run, tmp_path)
    (manifest,) = _manifests(cache)
    names = json.loads(manifest.read_text())["executables"]
    assert {n.split("-")[0] for n in names} >= {"solve_map", "vgh_rows", "prior_terms", "batch"}
    assert all((cache / "traced" / n).is_file() for n in names)
    monkeypatch.setenv("BAYESCAL_CACHE_DIR", str(cache))
    runtime.clear_compiled()  # this process loads again, from the copy
    where, real = [], runtime._deserialised

    def recorded(p):
        where.append((p.name, threading.current_thread().name))
        return real(p)

    monkeypatch.setattr(runtime, "_deserialised", recorded)
    capsys.readouterr()
    assert main(["fit", str(path), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    runtime.clear_compiled()  # the next test loads from the run's own folder
    assert sorted(n for n, _ in where) == sorted(names)  # each once
    assert {t for _, t in where} == {"bayescal-preload"}
    for key in ("offset", "matrix"):
        np.testing.assert_array_equal(again[key], first[key])
    np.testing.assert_array_equal(again["uncertainty"]["offset"], first["uncertainty"]["offset"])


def test_a_manifest_that_cannot_be_read_or_names_what_is_gone_changes_nothing(first_run, tmp_path):
    """A manifest that is not JSON is written anew; one that names a program that is gone, or one that is damaged,
    leaves that program to the fit, which loads or makes it as ever: the same calibration each time."""
    path, cache, first = _cache_copy(first_run, tmp_path)
    (manifest,) = _manifests(cache)
    names = json.loads(manifest.read_text())["executables"]
    manifest.write_text("not a manifest")
    np.testing.assert_array_equal(_fit(path, cache)["offset"], first["offset"])
    assert json.loads(manifest.read_text())["executables"] == names
    manifest.write_text(json.dumps({"executables": ["gone-0123.xla"] + names}))
    (cache / "traced" / names[0]).unlink()
    (cache / "traced" / names[1]).write_bytes(b"not a program")
    again = _fit(path, cache)
    np.testing.assert_array_equal(again["offset"], first["offset"])
    np.testing.assert_array_equal(again["uncertainty"]["offset"], first["uncertainty"]["offset"])
    assert json.loads(manifest.read_text())["executables"] == names  # what this run used, in its order
    assert (cache / "traced" / names[0]).is_file() and (cache / "traced" / names[1]).read_bytes() != b"not a program"


def _maps() -> int:
    with open("/proc/self/maps", "rb") as f:
        return f.read().count(b"\n")


@pytest.mark.skipif(not os.path.exists("/proc/self/maps"), reason="memory maps are counted from Linux's /proc")
def test_clear_compiled_lets_go_of_the_programs_memory_maps_and_calls_still_work():
    """Each compiled program holds memory maps (a process may hold vm.max_map_count): 40 jitted programs and a
    traced_once one (saved in the run's cache folder), then clear_compiled gives back what they held, and every
    function still computes."""
    jax, jnp = runtime.jax, runtime.jnp
    runtime.clear_compiled()
    before = _maps()
    double = runtime.traced_once(jax.jit(lambda x: 2.0 * x + 1.0), "test_double")
    fns = [jax.jit(lambda x, k=k: jnp.sin(x) * k) for k in range(40)]
    for k, f in enumerate(fns):
        f(jnp.ones(k + 1)).block_until_ready()
    assert float(double(jnp.ones(3))[0]) == 3.0
    grown = _maps()
    assert grown - before > 80, (before, grown)  # three to seven a program
    runtime.clear_compiled()
    assert _maps() - before < 0.35 * (grown - before), (before, grown, _maps())  # measured: 60 of 300 stay
    assert float(fns[7](jnp.ones(2))[1]) == pytest.approx(7 * np.sin(1.0))  # compiled again
    assert float(double(jnp.ones(3))[0]) == 3.0  # loaded again from its saved executable
