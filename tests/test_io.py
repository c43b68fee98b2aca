import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from topic_rl.io import StaleLockWarning, exclusive

HOLD = textwrap.dedent("""
    import os, sys, time
    from topic_rl.io import exclusive
    with exclusive(sys.argv[1], "a test file"):
        print("held", flush=True)
        if sys.argv[2] == "die":
            os.kill(os.getpid(), 9)  # killed while holding it: no clean-up runs
        time.sleep(float(sys.argv[2]))
""")


def _holder(tmp_path, lock, how):
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(lock), how], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_lock_left_by_a_killed_job_is_taken_over_and_named(tmp_path):
    lock = tmp_path / "base.lock"
    proc = _holder(tmp_path, lock, "die")
    assert proc.wait(timeout=30) == -signal.SIGKILL
    tic = time.perf_counter()
    with pytest.warns(StaleLockWarning, match=rf"{lock}: the job that held this lock for a test file .* pid "
                                              rf"{proc.pid}.* ended without finishing; taking it over"):
        with exclusive(lock, "a test file"):
            pass
    assert time.perf_counter() - tic < 5  # the OS released it with the killed process
    assert not (tmp_path / "base.lock.owner").exists()  # finished cleanly: no record left
    with exclusive(lock, "a test file"):  # and the next holder finds nothing stale
        pass


def test_a_held_lock_makes_the_next_job_wait(tmp_path, capsys):
    lock = tmp_path / "eval.lock"
    proc = _holder(tmp_path, lock, "2")
    tic = time.perf_counter()
    with exclusive(lock, "a test file", poll_s=0.2):
        waited = time.perf_counter() - tic
    proc.wait(timeout=30)
    assert waited > 1.0
    assert f"waiting for a test file: {lock} is held by" in capsys.readouterr().out
    assert os.path.exists(lock)
