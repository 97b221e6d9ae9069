import os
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
    from hypothesis import settings

    settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
    if os.environ.get("CI", "").lower() == "true":
        settings.load_profile("ci")
except ImportError:  # pragma: no cover - hypothesis comes with the test extra
    pass


# Longest tests first (tests/durations.txt: seconds and node id of the longest ones, from `pytest --durations=60`),
# handed out one at a time (--maxschedchunk=1, unless given): xdist's load scheduling otherwise starts each worker
# on a contiguous quarter of its share, which gave the longest 86 tests all to one worker (20 min against 10).
# With the long ones first and one at a time, neither worker is left running one alone at the end.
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


# One compilation cache for the whole run, in a folder of its own (removed at the end): the two workers, the
# tests that fit in process and the CLI the tests start in subprocesses (they inherit $BAYESCAL_CACHE_DIR) share
# what each compiled, as the CLI's calls on one machine do. Where $BAYESCAL_CACHE_DIR is set, that one is used.
# Only programs that took CACHE_MIN_SECONDS to compile are written (the CLI writes every one: with that, the many
# small eager programs of a long statistical test were each written to disk, and one such test took ten minutes).
CACHE_MIN_SECONDS = 0.1


def pytest_configure(config):
    if getattr(config.option, "maxschedchunk", 0) is None:
        config.option.maxschedchunk = 1
    if hasattr(config, "workerinput") or os.environ.get("BAYESCAL_CACHE_DIR"):
        return  # a worker inherits the controller's folder
    import tempfile

    config._bayescal_cache = os.environ["BAYESCAL_CACHE_DIR"] = tempfile.mkdtemp(prefix="bayescal-test-cache-")


def pytest_unconfigure(config):
    folder = getattr(config, "_bayescal_cache", None)
    if folder:
        import shutil

        shutil.rmtree(folder, ignore_errors=True)
        os.environ.pop("BAYESCAL_CACHE_DIR", None)


@pytest.fixture(autouse=True)
def _shared_compilation_cache():
    """Every test starts with the run's compilation cache on, at the tests' threshold (a CLI call in process sets
    its own)."""
    from bayescal import runtime

    runtime.enable_compilation_cache()
    jax.config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_SECONDS)
    yield
    if _memory_maps() > MAX_MAPS * MAPS_CLEAR_AT:
        runtime.clear_compiled()


# A worker that compiles program after program holds three to seven memory maps for each (its machine code), and a
# process may hold vm.max_map_count of them (65 530 by default): past that, compiling fails with "LLVM compilation
# error: Cannot allocate memory" and the worker aborts (a whole run here, and CI, crashed so near its end). Past
# MAPS_CLEAR_AT of the limit, a test's end lets go of every compiled program (runtime.clear_compiled): later tests
# load or compile theirs again.
MAPS_CLEAR_AT = 0.6


def _max_maps() -> int:
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read())
    except (OSError, ValueError):
        return 65530


MAX_MAPS = _max_maps()


def _memory_maps() -> int:
    try:
        with open("/proc/self/maps", "rb") as f:
            return f.read().count(b"\n")
    except OSError:  # not Linux: no such limit to watch
        return 0


# A test whose worker dies (a native fault, SIGSEGV or SIGABRT inside a compiled library: CI saw one, the memory-map
# limit that the fixture above now keeps the workers from) is run once more, on the fresh worker xdist starts in its
# place; a second crash fails it. Every such test is named at the end of the run: never silent.
CRASH_RERUNS = 1
_CRASHED: dict[str, int] = {}


@pytest.hookimpl(optionalhook=True)
def pytest_handlecrashitem(crashitem, report, sched):
    crashes = _CRASHED[crashitem] = _CRASHED.get(crashitem, 0) + 1
    if crashes <= CRASH_RERUNS:
        sched.mark_test_pending(crashitem)
        report.outcome = "rerun"
    return True


def pytest_report_teststatus(report):
    if report.outcome == "rerun":
        return "rerun", "R", "RERUN (its worker crashed)"
    return None


def pytest_terminal_summary(terminalreporter):
    if _CRASHED:
        terminalreporter.write_sep("=", "tests whose worker crashed", red=True)
        for node, crashes in _CRASHED.items():
            again = "failed" if crashes > CRASH_RERUNS else "run again"
            terminalreporter.write_line(f"{node}: its worker crashed {crashes}× ({again})")
