"""Where a test run's time goes to compiling: a pytest plugin that sums jax's own compile events per test.

    .venv/bin/python -m pytest -n 2 tests -p benchmarks.compile_events     # writes $COMPILE_EVENTS_DIR/*.json
    .venv/bin/python -m benchmarks.compile_events                          # the totals and the tests most compiled

Each worker (and the controller) writes ``events-<worker>.json`` into ``$COMPILE_EVENTS_DIR`` (default
``/tmp/bayescal-compile-events``): for each test its wall time and the seconds of each jax duration event
(``/jax/core/compile/backend_compile_duration``, tracing, lowering, cache retrievals), and for each compiled
function its count and compile seconds (jax's "Finished XLA compilation" log lines). Programs compiled in
subprocesses (the CLI the tests start) are not counted.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import re
import sys
import time
from pathlib import Path

import pytest

FOLDER = Path(os.environ.get("COMPILE_EVENTS_DIR", "/tmp/bayescal-compile-events"))
_PATTERN = re.compile(r"Finished XLA compilation of (.*) in ([0-9.e-]+) sec")
_state: dict = {"node": None}
_per_test: dict = collections.defaultdict(lambda: collections.defaultdict(float))
_per_function: dict = collections.defaultdict(lambda: [0, 0.0])


def _on_duration(event, duration, **_):
    if _state["node"] is not None:
        _per_test[_state["node"]][event] += duration


class _CompileLines(logging.Handler):
    def emit(self, record):
        m = _PATTERN.search(record.getMessage())
        if m:
            _per_function[m.group(1)][0] += 1
            _per_function[m.group(1)][1] += float(m.group(2))


def pytest_configure(config):
    import jax

    jax.monitoring.register_event_duration_secs_listener(_on_duration)
    jax.config.update("jax_log_compiles", True)
    logging.getLogger("jax._src.dispatch").addHandler(_CompileLines())


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _state["node"] = item.nodeid
    start = time.perf_counter()
    yield
    _per_test[item.nodeid]["wall"] += time.perf_counter() - start
    _state["node"] = None


def pytest_unconfigure(config):
    FOLDER.mkdir(parents=True, exist_ok=True)
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    (FOLDER / f"events-{worker}.json").write_text(json.dumps(
        {"tests": {k: dict(v) for k, v in _per_test.items()}, "functions": dict(_per_function)}))


def summary(folder: Path = FOLDER, top: int = 20) -> str:
    totals, functions, tests = collections.defaultdict(float), collections.defaultdict(lambda: [0, 0.0]), []
    for path in sorted(folder.glob("events-*.json")):
        data = json.loads(path.read_text())
        for node, events in data["tests"].items():
            for k, v in events.items():
                totals[k] += v
            tests.append((events.get("wall", 0.0), events.get("/jax/core/compile/backend_compile_duration", 0.0), node))
        for name, (count, seconds) in data["functions"].items():
            functions[name][0] += count
            functions[name][1] += seconds
    lines = ["seconds summed over the tests:"] + [f"  {v:8.1f}  {k}" for k, v in sorted(totals.items(), key=lambda kv: -kv[1])]
    lines += ["compiled functions (seconds, count):"] + [
        f"  {s:8.1f} {c:5d}  {name}" for name, (c, s) in sorted(functions.items(), key=lambda kv: -kv[1][1])[:top]]
    lines += ["tests (wall s, backend compile s):"] + [f"  {w:7.1f} {c:7.1f}  {n}" for w, c, n in sorted(tests, reverse=True)[:top]]
    return "\n".join(lines)


if __name__ == "__main__":
    print(summary(Path(sys.argv[1]) if len(sys.argv) > 1 else FOLDER))
