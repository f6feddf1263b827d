"""Fault injection: nothing a kill, an interrupt, a second writer or a hostile plug-in does loses a
result or makes a wrong one look right (issue "Nothing lost, nothing silently wrong")."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pandas as pd
import pytest
import torch

from bench.cli.main import main
from bench.storage.run_folder import RunFolder, validate_run
from optimizers import Progress, make, register

ROOT = Path(__file__).resolve().parents[1]
RAW = ("records", "params", "traces", "residuals", "cases")
SMALL = ["--methods", "lm,pso", "--cases", "3", "--quiet"]


def raw_frames(folder: Path) -> dict[str, pd.DataFrame]:
    """The raw tables of a run without the wall times (the one thing a rerun may change)."""
    return {name: pd.read_csv(folder / f"{name}.csv").drop(columns=["seconds"], errors="ignore") for name in RAW}


def assert_same_records(a: Path, b: Path) -> None:
    for name, frame in raw_frames(a).items():
        pd.testing.assert_frame_equal(frame, raw_frames(b)[name], check_exact=True, obj=name)


def checksums(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def calbench(*argv: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "bench", *argv], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kwargs)


@pytest.fixture(scope="module")
def complete_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("complete") / "run"
    assert main(["run", *SMALL, "--out", str(out)]) == 0
    return out


# --- the run folder ------------------------------------------------------------------------------


KILL_AT_WRITE = textwrap.dedent('''
    import os, signal, sys
    import bench.storage.run_folder as rundir
    kill_at, calls = int(sys.argv[1]), [0]
    write, exchange = rundir.write_atomically, rundir._exchange
    def write_then_die(path, data, **options):
        calls[0] += 1
        if calls[0] == kill_at:  # SIGKILL halfway through this file
            with open(str(path) + ".part", "wb") as f:
                f.write(data[: len(data) // 2])
            os.kill(os.getpid(), signal.SIGKILL)
        write(path, data, **options)
    def die_before_exchange(a, b):
        if kill_at == 0:
            os.kill(os.getpid(), signal.SIGKILL)
        return exchange(a, b)
    rundir.write_atomically, rundir._exchange = write_then_die, die_before_exchange
    from bench.cli.main import main
    sys.exit(main(sys.argv[2:]))
''')


@pytest.mark.parametrize("kill_at", [pytest.param(k, marks=pytest.mark.slow) for k in (1, 4, 11, 16, 17)] + [0],
                         ids=lambda k: f"write{k}" if k else "swap")
def test_sigkill_while_writing_leaves_the_previous_run_intact(complete_run, tmp_path, kill_at):
    """The writes of a 3-case run of two methods: 1 the staging run.json, 2-10 the cell checkpoints,
    11-15 the raw CSV files, 16 env.json, 17-18 run.json; 0 kills just before the swap. Killed at
    any of them, the folder still holds the previous complete run, and report reads it."""
    out = tmp_path / "run"
    subprocess.run(["cp", "-r", str(complete_run), str(out)], check=True)
    before = checksums(out)
    done = subprocess.run([sys.executable, "-c", KILL_AT_WRITE, str(kill_at), "run", *SMALL, "--out", str(out),
                           "--force", "--methods", "lm,ekf"], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == -signal.SIGKILL, done.stderr
    assert checksums(out) == before
    assert validate_run(out) == []
    assert main(["report", str(out), "--reference", "lm"]) == 0
    # and the interrupted rerun still completes from what it had written
    assert main(["run", *SMALL, "--out", str(out), "--force", "--methods", "lm,ekf", "--resume"]) == 0
    assert set(pd.read_csv(out / "records.csv")["method"]) == {"before", "lm", "ekf"}
    assert validate_run(out) == []


def test_sigint_then_resume_gives_the_records_of_an_uninterrupted_run(complete_run, tmp_path):
    out = tmp_path / "run"
    argv = ["run", *SMALL, "--out", str(out)]
    process = calbench(*argv)
    cells = out.parent / f".{out.name}.partial" / "cells"
    deadline = time.monotonic() + 120
    while len(list(cells.glob("*.json"))) < 3 and time.monotonic() < deadline:
        time.sleep(0.02)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 130, err
    assert "interrupted (SIGINT)" in err and "--resume" in err and "Traceback" not in err
    assert not out.exists()  # nothing half-written in the run's place
    kept = len(list(cells.glob("*.json")))
    assert 3 <= kept < 3 * 3
    assert main([*argv, "--resume"]) == 0
    assert_same_records(out, complete_run)
    assert json.loads((out / "env.json").read_text())["resumed_cells"] == kept


def test_a_resume_computes_again_the_checkpoints_a_machine_crash_garbled(complete_run, tmp_path, monkeypatch, capsys):
    """Checkpoints are not forced to the disk (bench.storage.run_folder.CellStore), so a crash of the machine may
    leave one cut
    or empty. A resume finds them, says so, computes those cells again and ends with the records of an
    uninterrupted run."""
    out = tmp_path / "run"
    argv = ["run", *SMALL, "--out", str(out)]

    class MachineDown(Exception):
        pass

    def crash(*args, **kwargs):
        raise MachineDown

    with monkeypatch.context() as patched:  # the cells are written, the folder never
        patched.setattr(RunFolder, "commit", crash)
        with pytest.raises(MachineDown):
            main(argv)
    cells = sorted((out.parent / f".{out.name}.partial" / "cells").glob("*.json"))
    assert len(cells) == 3 * 3
    cells[0].write_text(cells[0].read_text()[:100])
    cells[1].write_bytes(b"")
    capsys.readouterr()
    assert main([*argv, "--resume"]) == 0
    err = capsys.readouterr().err
    assert f"{cells[0]} did not read back" in err and f"{cells[1]} did not read back" in err
    assert_same_records(out, complete_run)
    assert json.loads((out / "env.json").read_text())["resumed_cells"] == 3 * 3 - 2

def _descendants(pid: int) -> set[int]:
    """Every process below ``pid``: its workers (forked by it or by its fork server), the server and the resource
    tracker."""
    found: set[int] = set()
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            found |= {int(c) for c in (task / "children").read_text().split()}
    except FileNotFoundError:
        return found
    for child in list(found):
        found |= _descendants(child)
    return found


def _command_line(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except FileNotFoundError:
        return b""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


@pytest.mark.parametrize("how", [signal.SIGINT, signal.SIGKILL], ids=["sigint", "sigkill"])
def test_stopping_a_two_job_run_ends_its_workers(tmp_path, how):
    out = tmp_path / "run"
    # 40 cases: the run lasts seconds past its first checkpoint (6 had ended half a second after it)
    process = calbench("run", "--methods", "bipso,pso", "--cases", "40", "--jobs", "2", "--quiet", "--out", str(out))
    cells = out.parent / f".{out.name}.partial" / "cells"
    deadline = time.monotonic() + 120
    while not list(cells.glob("*.json")) and time.monotonic() < deadline:
        time.sleep(0.02)
    workers = _descendants(process.pid)
    assert len(workers) >= 2, "the run should have started two workers"
    forked = [w for w in workers if _command_line(w) == _command_line(process.pid)]  # not exec'd: a fork of calbench
    assert len(forked) >= 2, "the CLI forks its --jobs workers from itself (bench.experiment.processes.cell_context)"
    process.send_signal(how)
    process.communicate(timeout=60)
    deadline = time.monotonic() + 20
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers)
    if how == signal.SIGINT:
        assert process.returncode == 130
    assert list(cells.glob("*.json")), "finished cells are kept"


def test_a_second_writer_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    holder = RunFolder(out)
    holder.lock()
    try:
        assert main(["run", *SMALL, "--out", str(out)]) == 2
    finally:
        holder.close()
    assert "another calbench process is writing" in capsys.readouterr().err
    assert not out.exists()
    assert not list(tmp_path.glob(".*.lock"))  # the holder removed its lock file as it let go
    assert main(["run", *SMALL, "--out", str(out)]) == 0  # and the next writer takes the path afresh
    assert not list(tmp_path.glob(".*.lock"))


def test_a_second_process_cannot_write_into_a_running_run(tmp_path, capsys):
    out = tmp_path / "run"
    first = calbench("run", "--methods", "bipso,pso", "--cases", "6", "--quiet", "--out", str(out))
    cells = out.parent / f".{out.name}.partial" / "cells"
    deadline = time.monotonic() + 120
    while not list(cells.glob("*.json")) and time.monotonic() < deadline:
        time.sleep(0.02)
    try:
        assert main(["run", *SMALL, "--out", str(out), "--force"]) == 2
        assert main(["run", *SMALL, "--out", str(out), "--resume"]) == 2
    finally:
        first.kill()
        first.communicate()
    assert capsys.readouterr().err.count("another calbench process is writing") == 2


def test_an_existing_run_is_kept_unless_forced(complete_run, tmp_path, capsys):
    out = tmp_path / "run"
    subprocess.run(["cp", "-r", str(complete_run), str(out)], check=True)
    assert main(["run", *SMALL, "--out", str(out)]) == 2
    assert "holds a run already; pass --force" in capsys.readouterr().err
    assert main(["run", "--methods", "lm", "--cases", "2", "--quiet", "--out", str(out), "--force"]) == 0
    assert set(pd.read_csv(out / "records.csv")["method"]) == {"before", "lm"}
    assert validate_run(out) == []
    assert not (tmp_path / ".run.partial").exists()


@pytest.mark.parametrize("where", ["file", "under-a-file", "foreign-folder"])
def test_an_unusable_out_is_refused_before_any_computation(tmp_path, capsys, where):
    target = tmp_path / "taken"
    if where == "file":
        target.write_text("not a folder")
    elif where == "under-a-file":
        (tmp_path / "file").write_text("x")
        target = tmp_path / "file" / "run"
    else:
        target.mkdir()
        (target / "thesis.tex").write_text("keep me")
    started = time.perf_counter()
    assert main(["run", *SMALL, "--out", str(target), "--force"]) == 2
    err = capsys.readouterr().err
    assert "calbench: error:" in err and "Traceback" not in err and str(target) in err
    assert time.perf_counter() - started < 30  # refused up front, not after the run (a generous bound)
    if where == "foreign-folder":
        assert (target / "thesis.tex").read_text() == "keep me"


# --- report validates --------------------------------------------------------------------------


@pytest.mark.parametrize("damage", ["cut-records", "negative-rmse", "deleted-row", "cut-traces", "no-manifest"])
def test_report_refuses_a_damaged_folder(complete_run, tmp_path, capsys, damage):
    out = tmp_path / "run"
    subprocess.run(["cp", "-r", str(complete_run), str(out)], check=True)
    records = out / "records.csv"
    if damage == "cut-records":
        records.write_bytes(records.read_bytes()[: len(records.read_bytes()) // 2])
    elif damage == "negative-rmse":
        frame = pd.read_csv(records)
        frame.loc[1, "rmse"] = -frame.loc[1, "rmse"]
        frame.to_csv(records, index=False)
    elif damage == "deleted-row":
        pd.read_csv(records).drop(index=2).to_csv(records, index=False)
    elif damage == "cut-traces":
        traces = out / "traces.csv"
        traces.write_bytes(traces.read_bytes()[:500])
    else:
        (out / "run.json").unlink()
    report_before = (out / "table6.md").read_bytes()
    assert main(["report", str(out), "--reference", "lm"]) == 2
    err = capsys.readouterr().err
    assert "fails validation" in err and "--allow-partial" in err and "Traceback" not in err
    assert (out / "table6.md").read_bytes() == report_before and not (out / "report.md").exists()
    assert main(["report", str(out), "--reference", "lm", "--allow-partial"]) == 0
    assert "built with `--allow-partial`" in (out / "report.md").read_text()


def test_allow_partial_on_records_cut_to_nothing_says_why_there_is_no_report(complete_run, tmp_path, capsys):
    """Issue 31: it said only "no calibrated method succeeded", as if the methods had failed."""
    out = tmp_path / "run"
    subprocess.run(["cp", "-r", str(complete_run), str(out)], check=True)
    records = out / "records.csv"
    records.write_bytes(records.read_bytes()[:400])
    assert main(["report", str(out), "--allow-partial"]) == 2
    err = capsys.readouterr().err.strip()
    assert "too little is left to report" in err and "records.csv differs from its checksum" in err
    assert len(err.splitlines()) == 1 and not (out / "report.md").exists()


def test_validation_names_what_is_wrong(complete_run, tmp_path):
    out = tmp_path / "run"
    subprocess.run(["cp", "-r", str(complete_run), str(out)], check=True)
    frame = pd.read_csv(out / "records.csv")
    frame = frame[~((frame.method == "pso") & (frame.case == 1))]
    frame.loc[frame.index[0], "status"] = "fine"
    frame.to_csv(out / "records.csv", index=False)
    problems = " | ".join(validate_run(out))
    assert "records.csv differs from its checksum" in problems
    assert "lacks 1 of the 9 expected method × case records (first: pso case 1 (paper rule))" in problems
    assert "unknown status(es) fine" in problems


# --- isolated plug-ins ---------------------------------------------------------------------------


@register("test-vandal")
@dataclasses.dataclass(frozen=True)
class Vandal:
    """Edits the start and the bounds in place, then raises."""

    def minimize(self, problem, x0, stop, generator):
        x0 += 10.0
        problem.lower.sub_(10.0)
        problem.upper.add_(10.0)
        raise RuntimeError("vandalised")


@register("test-sleeper")
@dataclasses.dataclass(frozen=True)
class Sleeper:
    """Never returns (and swallows ordinary exceptions)."""

    def minimize(self, problem, x0, stop, generator):
        while True:
            try:
                time.sleep(0.05)
            except Exception:
                pass


@register("test-exits")
@dataclasses.dataclass(frozen=True)
class Exits:
    """Calls sys.exit."""

    code: int = 3

    def minimize(self, problem, x0, stop, generator):
        sys.exit(self.code)


@register("test-interrupts")
@dataclasses.dataclass(frozen=True)
class RaisesKeyboardInterrupt:
    """Raises KeyboardInterrupt itself."""

    def minimize(self, problem, x0, stop, generator):
        raise KeyboardInterrupt


@register("test-escapes")
@dataclasses.dataclass(frozen=True)
class Escapes:
    """Returns a point outside the box with the status 'converged'."""

    def minimize(self, problem, x0, stop, generator):
        progress = Progress(problem, stop, x0)
        outside = x0.clone()
        outside[0] = problem.upper[0] + 9.9
        progress.record(outside, 0.0)
        return progress.result()


@register("test-bad-status")
@dataclasses.dataclass(frozen=True)
class InventsAStatus:
    """Returns a status outside the vocabulary."""

    def minimize(self, problem, x0, stop, generator):
        return dataclasses.replace(Progress(problem, stop, x0).result(), status="great")


def records_of(out: Path) -> pd.DataFrame:
    return pd.read_csv(out / "records.csv").set_index(["method", "case"])


def test_a_plugin_that_edits_its_inputs_and_raises_cannot_reach_the_next_method(complete_run, tmp_path):
    out = tmp_path / "run"
    assert main(["run", "--methods", "test-vandal,lm,pso", "--cases", "3", "--quiet", "--out", str(out)]) == 0
    records = records_of(out)
    assert (records.loc["test-vandal", "status"] == "failed").all()
    assert records.loc["test-vandal", "message"].str.contains("RuntimeError: vandalised").all()
    clean = raw_frames(complete_run)
    for name, frame in raw_frames(out).items():
        if "method" in frame.columns:
            frame = frame[frame["method"] != "test-vandal"].reset_index(drop=True)
        pd.testing.assert_frame_equal(frame, clean[name], check_exact=True, obj=name)


def test_a_hanging_plugin_is_recorded_as_timeout_and_the_run_completes(tmp_path):
    out = tmp_path / "run"
    started = time.perf_counter()
    assert main(["run", "--methods", "test-sleeper,lm", "--cases", "2", "--timeout", "0.5", "--quiet",
                 "--out", str(out)]) == 0
    records = records_of(out)
    assert (records.loc["test-sleeper", "status"] == "timeout").all()
    assert records.loc["test-sleeper", "message"].str.contains("time limit of 0.5 s").all()
    assert (records.loc["lm", "status"] != "timeout").all() and records.loc["lm", "rmse"].notna().all()
    # the limit is on the wall; the recorded seconds are CPU time (optimizers.progress.clock), which a sleep does
    # not use
    assert records.loc["test-sleeper", "seconds"].between(0, 0.5, inclusive="left").all()
    assert time.perf_counter() - started < 120
    assert validate_run(out) == []


@pytest.mark.parametrize("spec, status, message", [
    ("test-exits", "failed", "the method called sys.exit(3)"),
    ("test-interrupts", "failed", "the method raised KeyboardInterrupt"),
    ("test-escapes", "out_of_bounds", "da1 = 14.9 mm above its upper bound 5 mm"),
    ("test-bad-status", "failed", "returned status 'great', not one of"),
])
def test_misbehaving_plugins_are_recorded_not_fatal(tmp_path, spec, status, message):
    out = tmp_path / "run"
    assert main(["run", "--methods", f"{spec},lm", "--cases", "1", "--quiet", "--out", str(out)]) == 0
    records = records_of(out)
    assert records.loc[(spec, 0), "status"] == status
    assert message in records.loc[(spec, 0), "message"]
    assert records.loc[("lm", 0), "status"] in ("converged", "max_iter")
    table = (out / "table6.md").read_text()
    assert f"| {spec} | 0 (1) |" in table  # left out of the means, counted as failed


def test_a_swarm_too_large_for_memory_fails_its_cell_not_the_machine(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "--methods", "pso:swarm_size=100000000,lm", "--cases", "1", "--memory-limit", "2",
                 "--quiet", "--out", str(out)]) == 0
    record = records_of(out).loc[("pso:swarm_size=100000000", 0)]
    assert record["status"] == "failed" and "out of memory" in record["message"] and "2.0 GiB" in record["message"]


def test_the_run_folder_keeps_finished_cells_when_the_disk_fails(tmp_path, monkeypatch, capsys):
    import bench.storage.run_folder as rundir

    write, calls = rundir.write_atomically, []

    def fails_on_the_fourth(path, data, **options):
        calls.append(path)
        if len(calls) == 4:
            raise OSError(28, "No space left on device", str(path))
        write(path, data, **options)

    monkeypatch.setattr(rundir, "write_atomically", fails_on_the_fourth)
    out = tmp_path / "run"
    assert main(["run", *SMALL, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "No space left on device" in err and "--resume" in err and "Traceback" not in err
    monkeypatch.setattr(rundir, "write_atomically", write)
    kept = list((tmp_path / ".run.partial" / "cells").glob("*.json"))
    assert len(kept) == 2
    assert main(["run", *SMALL, "--out", str(out), "--resume"]) == 0
    assert validate_run(out) == []



# --- scale -------------------------------------------------------------------------------------


# The run's own peak: VmHWM of its memory map. Not getrusage's ru_maxrss, which Linux carries over exec from the
# process that forked it (the test runner, by then over 1 GiB in a whole suite: a run of 0.8 GB measured 1.1 GiB).
PEAK_MEMORY = textwrap.dedent('''
    import re, sys
    from pathlib import Path
    from bench.cli.main import main
    code = main(sys.argv[1:])
    print("peak_rss_kib", re.search(r"VmHWM:\\s*(\\d+) kB", Path("/proc/self/status").read_text()).group(1))
    sys.exit(code)
''')


@pytest.mark.slow
def test_a_million_rows_warn_once_and_stay_under_a_gigabyte(tmp_path):
    """1,000,000 rows with 1,000 suspicious x, y, z: one warning line, a small env.json, < 1 GiB peak."""
    import numpy as np

    from kinematics import IRB120, PoseSet, nominal_positions
    from kinematics.simulate import (
        ROBOTCALI_JOINT_RANGES_DEG,
        random_joint_angles,
        random_truth,
        simulate_cable_lengths,
    )

    generator = torch.Generator().manual_seed(5)
    q = random_joint_angles(1_000_000, ROBOTCALI_JOINT_RANGES_DEG, generator)
    lengths = simulate_cable_lengths(IRB120, q, random_truth(IRB120, generator), 0.05, generator)
    xyz = nominal_positions(PoseSet.from_angles(IRB120, q))
    xyz[::1000] += 10.0
    frame = pd.DataFrame(np.degrees(q.numpy()).round(4), columns=[f"q{i + 1}" for i in range(6)])
    frame["L"] = lengths.numpy().round(4)
    frame[["x", "y", "z"]] = xyz.numpy().round(3)
    data = tmp_path / "million.csv"
    frame.to_csv(data, index=False)
    del frame, q, lengths, xyz
    out = tmp_path / "run"
    done = subprocess.run([sys.executable, "-c", PEAK_MEMORY, "run", "--data", str(data), "--robot", "irb120",
                           "--methods", "lm", "--cases", "2", "--quiet", "--out", str(out)], cwd=ROOT,
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    warnings = [line for line in done.stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and "1000 row(s)" in warnings[0]
    assert (out / "env.json").stat().st_size < 20_000
    peak_kib = int(done.stdout.split("peak_rss_kib")[-1])
    assert peak_kib < 2**20, f"peak RSS {peak_kib / 2**10:.0f} MiB"


@register("test-claims-counts")
@dataclasses.dataclass(frozen=True)
class ClaimsCounts:
    """lm, then claims 10¹² residual evaluations and none of the Jacobians it evaluated."""

    def minimize(self, problem, x0, stop, generator):
        result = make("lm").minimize(problem, x0, stop, generator)
        return dataclasses.replace(result, residual_evals=10**12, jacobian_evals=0)


@register("test-claims-loss")
@dataclasses.dataclass(frozen=True)
class ClaimsLoss:
    """Returns its start with a loss trace of 1e-9 mm²: a trace that is not the loss at x."""

    def minimize(self, problem, x0, stop, generator):
        from optimizers import Result

        return Result(x=x0, loss_trace=torch.tensor([1e-9], dtype=torch.float64), trace=x0[None], iterations=0,
                      residual_evals=1, jacobian_evals=0, status="converged", message="")


def test_a_plug_in_s_counts_and_trace_are_not_taken_on_trust():
    """The records hold the evaluations the bench counted through the problem (lm's own, whatever the plug-in
    claims), and a loss trace that is not the loss at the returned parameters fails the cell, saying both."""
    from bench.data.datasets import synthetic_dataset
    from bench.experiment.cells import method_cell
    from bench.experiment.protocol import Protocol, make_cases

    dataset = synthetic_dataset(seed=0)
    protocol = Protocol(cases=1)
    case = make_cases(len(dataset), protocol)[0]
    honest = method_cell(dataset, case, "lm", protocol).record
    claims = method_cell(dataset, case, "test-claims-counts", protocol).record
    assert claims.status == honest.status and claims.rmse == honest.rmse
    assert (claims.residual_evals, claims.jacobian_evals) == (honest.residual_evals, honest.jacobian_evals)
    assert 0 < claims.residual_evals < 1000 and claims.jacobian_evals > 0
    lies = method_cell(dataset, case, "test-claims-loss", protocol).record
    assert lies.status == "failed"
    assert "the loss trace ends at 1e-09 mm², but the loss at the returned parameters is" in lies.message


def test_an_edited_cached_optimum_is_solved_again(tmp_path, monkeypatch):
    """The reference optimum's disk cache is not taken on trust: its numbers are recomputed at its point, and an
    entry whose stored objective the point does not give (here scaled by 0.01, which made every optimality gap
    100) is solved again, as is one whose point left the box."""
    import json

    from bench.data.datasets import synthetic_dataset
    from bench.experiment.cells import setup_case
    from bench.experiment.protocol import Protocol, make_cases
    from bench.experiment.reference_optimum import reference_optimum

    monkeypatch.setenv("CALBENCH_CACHE", str(tmp_path))
    data = synthetic_dataset()
    setup = setup_case(data, make_cases(len(data), Protocol(cases=1))[0])
    first, x = reference_optimum(setup, {"data": "synthetic"}, seed=0)
    again, _ = reference_optimum(setup, {"data": "synthetic"}, seed=0)
    assert not first.cached and again.cached and again.loss == pytest.approx(first.loss, rel=1e-12)
    (entry,) = (tmp_path / "optimum").iterdir()
    doc = json.loads(entry.read_text())
    entry.write_text(json.dumps({**doc, "loss": doc["loss"] * 0.01}))
    edited, _ = reference_optimum(setup, {"data": "synthetic"}, seed=0)
    assert not edited.cached and edited.loss == pytest.approx(first.loss, rel=1e-9)
    entry.write_text(json.dumps({**doc, "x": (x + 100.0).tolist()}))
    assert not reference_optimum(setup, {"data": "synthetic"}, seed=0)[0].cached


def test_a_signal_the_process_ignores_stays_ignored_during_a_run():
    """A shell starts a background job with SIGINT ignored: ``stop_on_signals`` leaves it ignored (as Python does)
    and still stops on SIGTERM; a SIGINT it does not ignore becomes the run's interruption. Both handlers are
    restored after the run."""
    from optimizers.interrupt import RunInterrupted, stop_on_signals

    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with stop_on_signals():
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            os.kill(os.getpid(), signal.SIGINT)  # ignored: nothing is raised
            with pytest.raises(RunInterrupted, match="SIGTERM"):
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(1)
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        signal.signal(signal.SIGINT, signal.default_int_handler)
        with stop_on_signals():
            with pytest.raises(RunInterrupted, match="SIGINT"):
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(1)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, before)
