"""benchmarks.compile_events: a pytest run with the plugin records each test's compile time and each compiled
function, and the summary names them."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_plugin_counts_a_tests_compiles_and_names_the_function(tmp_path):
    (tmp_path / "test_jits.py").write_text(
        "import jax, jax.numpy as jnp\n\n"
        "def test_compiles():\n"
        "    def doubled_sum(x):\n        return 2 * jnp.sum(x)\n\n"
        "    assert float(jax.jit(doubled_sum)(jnp.arange(4.0))) == 12.0\n\n"
        "def test_compiles_nothing():\n    assert 1 + 1 == 2\n")
    env = {**os.environ, "COMPILE_EVENTS_DIR": str(tmp_path / "events"),
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "benchmarks.compile_events",
                           str(tmp_path / "test_jits.py")], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    from benchmarks.compile_events import summary

    text = summary(tmp_path / "events")
    assert "jit(doubled_sum)" in text, text
    assert "test_jits.py::test_compiles" in text, text
    import json

    tests = json.loads(next((tmp_path / "events").glob("events-*.json")).read_text())["tests"]
    compiled = {node.split("::")[-1]: ev.get("/jax/core/compile/backend_compile_duration", 0.0) for node, ev in tests.items()}
    assert compiled["test_compiles"] > 0 and compiled["test_compiles_nothing"] == 0, tests
