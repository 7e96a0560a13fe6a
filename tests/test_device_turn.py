"""$CAVR_DEVICE_LOCK: runs that share one accelerator take turns on it (eval.jobs.runner)."""

import os
import subprocess
import sys

_HOLD = """
import sys, time
from eval.jobs.runner import take_device_turn
w = take_device_turn()
print(f"got {w:.3f} {time.time():.3f}", flush=True)
time.sleep(float(sys.argv[1]))
print(f"ending {time.time():.3f}", flush=True)
"""


def _start(env, hold):
    return subprocess.Popen([sys.executable, "-c", _HOLD, str(hold)], env=env,
                            stdout=subprocess.PIPE, text=True)


def test_a_second_run_waits_until_the_first_process_ends(tmp_path):
    env = dict(os.environ, CAVR_DEVICE_LOCK=str(tmp_path / "gpu.lock"))
    first = _start(env, 8.0)
    assert first.stdout.readline().startswith("got")  # the first has its turn
    second = _start(env, 0.0)
    got = second.stdout.readline().split()
    ending = first.stdout.readline().split()
    assert got[0] == "got" and ending[0] == "ending"
    # the second had its turn only after the first was ending, and it waited for it
    assert float(got[2]) >= float(ending[1]) and float(got[1]) > 1.0
    assert second.wait(30) == 0 and first.wait(30) == 0


def test_without_the_variable_there_is_no_wait(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "CAVR_DEVICE_LOCK"}
    out = subprocess.run([sys.executable, "-c", _HOLD, "0"], env=env, capture_output=True,
                         text=True, check=True).stdout
    assert out.startswith("got 0.000")
