"""The test run's own machinery (tests/conftest.py): a test that crashes its xdist worker is run once more
and named at the end; one that crashes every time fails the run."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

CRASHES = '''
import os, signal
from pathlib import Path

def test_crashes_once():
    mark = Path(os.environ["CRASH_MARK"])
    if not mark.exists():
        mark.write_text("crashed")
        os.kill(os.getpid(), signal.SIGSEGV)

def test_crashes_every_time():
    os.kill(os.getpid(), signal.SIGSEGV)

def test_fine():
    pass
'''


def test_a_crashed_worker_s_test_runs_once_more_and_is_named(tmp_path):
    shutil.copy(Path(__file__).with_name("conftest.py"), tmp_path / "conftest.py")
    (tmp_path / "test_crash.py").write_text(CRASHES)
    env = dict(os.environ, CRASH_MARK=str(tmp_path / "mark"))
    out = subprocess.run([sys.executable, "-m", "pytest", "-n", "2", "-p", "no:cacheprovider", "-q", str(tmp_path)],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 1, out.stdout[-3000:]  # the test that crashes every time fails the run
    assert "test_crashes_once: its worker crashed 1× (run again)" in out.stdout
    assert "test_crashes_every_time: its worker crashed 2× (failed)" in out.stdout
    assert "1 failed, 2 passed, 2 rerun" in out.stdout, out.stdout[-3000:]
