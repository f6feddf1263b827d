"""A method cannot escape its cell's limits (optimizers.limits): a time limit it switches off still ends it, and a
process it leaves running is ended with the cell (issue "Nothing silently wrong, round 2": a plug-in that disables
SIGALRM was never timed out; a plug-in's child that kept calbench's stdout blocked the caller)."""

import dataclasses
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pandas as pd
import pytest

from bench.cli.main import main
from optimizers import register
from optimizers.limits import CellTimeout, time_limit

ROOT = Path(__file__).resolve().parents[1]


@register("test-alarm-off")
@dataclasses.dataclass(frozen=True)
class AlarmOff:
    """Switches SIGALRM off, cancels the timer and never returns (and swallows ordinary exceptions)."""

    def minimize(self, problem, x0, stop, generator):
        signal.signal(signal.SIGALRM, signal.SIG_IGN)
        signal.setitimer(signal.ITIMER_REAL, 0)
        while True:
            try:
                time.sleep(0.01)
            except Exception:
                pass


def test_a_method_that_switches_the_alarm_off_is_timed_out_and_the_run_completes(tmp_path):
    out = tmp_path / "run"
    started = time.perf_counter()
    assert main(["run", "--methods", "test-alarm-off,lm", "--cases", "2", "--timeout", "0.3", "--quiet",
                 "--out", str(out)]) == 0
    records = pd.read_csv(out / "records.csv").set_index("method")
    assert (records.loc["test-alarm-off", "status"] == "timeout").all()
    assert records.loc["test-alarm-off", "message"].str.contains("time limit of 0.3 s").all()
    assert records.loc["lm", "rmse"].notna().all()
    assert signal.getsignal(signal.SIGALRM) is not signal.SIG_IGN  # the handler before the cell is back
    assert time.perf_counter() - started < 120  # a hang guard: the watchdog struck, no 600 s default


def test_the_watchdog_limits_a_thread_that_no_alarm_reaches():
    outcome = []

    def spin():
        try:
            with time_limit(0.2):
                while True:
                    sum(range(100))
        except CellTimeout:
            outcome.append("timeout")

    worker = threading.Thread(target=spin)
    worker.start()
    worker.join(60)
    assert outcome == ["timeout"] and not worker.is_alive()


def test_a_body_that_ends_in_time_sees_no_late_raise():
    """1000 bodies ending just before their limit: the watchdog's raise never reaches the code after them."""
    for _ in range(1000):
        with time_limit(10.0):
            pass
    time.sleep(0.1)  # a raise still on its way would arrive here


LEAVES_A_CHILD = textwrap.dedent('''
    import dataclasses, subprocess, sys
    from optimizers import Progress, make, register

    @register("test-leaves-child")
    @dataclasses.dataclass(frozen=True)
    class LeavesChild:
        """Starts a child that sleeps for ten minutes holding this process's stdout, and a grandchild whose parent
        exits at once (an orphan), then runs lm."""

        def minimize(self, problem, x0, stop, generator):
            child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
            orphaner = subprocess.Popen([sys.executable, "-c",
                "import subprocess, sys; p = subprocess.Popen([sys.executable, '-c', 'import time; "
                "time.sleep(600)']); print(p.pid, flush=True)"], stdout=subprocess.PIPE, text=True)
            orphan = int(orphaner.stdout.readline())
            orphaner.wait()
            with open(sys.argv[1], "a") as pids:
                pids.write(f"{child.pid} {orphan}\\n")
            return make("lm").minimize(problem, x0, stop, generator)

    from bench.cli.main import main
    sys.exit(main(sys.argv[2:]))
''')


def _running(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="ending a cell's processes needs Linux's /proc")
def test_processes_a_method_leaves_running_end_with_its_cell(tmp_path):
    pids = tmp_path / "pids.txt"
    caller = subprocess.Popen([sys.executable, "-c", LEAVES_A_CHILD, str(pids), "run", "--methods",
                               "test-leaves-child", "--cases", "2", "--quiet", "--out", str(tmp_path / "run")],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _, err = caller.communicate(timeout=300)  # the pipes close when calbench exits, not ten minutes later
    finally:
        caller.kill()
    assert caller.returncode == 0, err
    left = [int(pid) for line in pids.read_text().split("\n") if line for pid in line.split()]
    assert len(left) == 4
    assert not any(_running(pid) for pid in left), [pid for pid in left if _running(pid)]
    records = pd.read_csv(tmp_path / "run" / "records.csv").set_index("method")
    assert records.loc["test-leaves-child", "rmse"].notna().all()


def test_a_child_the_cell_did_not_start_is_left_alone(tmp_path):
    """A process running before the cell (a pool worker, the caller's own) is not the cell's to end."""
    before = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        assert main(["run", "--methods", "lm", "--cases", "1", "--quiet", "--out", str(tmp_path / "run")]) == 0
        assert before.poll() is None and _running(before.pid)
    finally:
        before.kill()
        before.wait()
