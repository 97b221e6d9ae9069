import signal

import jax
import pytest

# A test run started as a shell's background job (`make test &`, nohup) inherits SIGINT ignored, and so would
# every `bayescal record/emulate/view` the tests start and stop with SIGINT, as a user does with Ctrl-C.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

# Hypothesis: with CI=true every run draws the same examples (derandomised); locally a fresh draw each run.
try:
    import os

    from hypothesis import settings

    settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
    if os.environ.get("CI", "").lower() == "true":
        settings.load_profile("ci")
except ImportError:  # pragma: no cover - hypothesis comes with the test extra
    pass


# Longest tests first (tests/durations.txt: seconds and node id of the longest ones, from `pytest --durations=60`):
# xdist hands tests to its workers in collection order, so with the long ones first neither worker is left
# running one alone at the end (the whole suite's time is then about its total over the workers).
def _durations():
    from pathlib import Path

    path = Path(__file__).with_name("durations.txt")
    out = {}
    for line in path.read_text().splitlines() if path.exists() else []:
        seconds, _, node = line.strip().partition(" ")
        if node and not line.startswith("#"):
            out[node.strip()] = float(seconds)
    return out


def pytest_collection_modifyitems(config, items):
    longest = _durations()
    items.sort(key=lambda item: -longest.get(item.nodeid, 0.0))  # stable: the rest keep their order


@pytest.fixture(autouse=True)
def _no_compilation_cache_after_the_cli():
    """A test that runs the CLI in process (``main([...])``) turns JAX's persistent compilation cache on for the
    rest of its worker; every later compilation, in any test, was then written to it (a gyro test went from 46 s
    to over ten minutes when it came after one). Each test starts with the cache as the process started."""
    yield
    from bayescal import runtime

    if runtime.compilation_cache_enabled():
        runtime.disable_compilation_cache()
