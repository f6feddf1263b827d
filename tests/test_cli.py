"""The command line: run, methods, and clear errors for bad input."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pandas as pd
import pytest

from bench.cli.main import main


def test_run_writes_the_run_folder(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "--methods", "lm", "--cases", "2", "--out", str(out), "--quiet"]) == 0
    for name in ("records.csv", "params.csv", "traces.csv", "residuals.csv", "cases.csv", "env.json", "table6.md"):
        assert (out / name).stat().st_size > 0, name
    records = pd.read_csv(out / "records.csv")
    assert set(records["method"]) == {"before", "lm"} and set(records["case"]) == {0, 1}
    for column in ("method", "case", "rmse", "mae", "std", "max", "seconds", "iterations", "status"):
        assert column in records.columns
    env = json.loads((out / "env.json").read_text())
    assert env["seed"] == 0 and env["threads"] >= 1 and env["versions"]["torch"]
    assert env["data"]["name"] == "synthetic" and "calbench run" in env["command"]
    table = (out / "table6.md").read_text()
    assert "| M2 lm |" in table and "| Before |" in table
    printed = capsys.readouterr().out
    assert "| M2 lm |" in printed and str(out) in printed


def test_methods_lists_registered_with_descriptions(capsys):
    assert main(["methods"]) == 0
    printed = capsys.readouterr().out
    line = next(line for line in printed.splitlines() if line.startswith("lm "))
    assert "M2" in line and "Levenberg" in line


@pytest.mark.parametrize("argv, message", [
    (["run", "--methods", "nonexistent"], "unknown method 'nonexistent'; known methods:"),
    (["run", "--methods", "lm:nope=1"], "bad setting 'nope=1'"),
    (["run", "--data", "/no/such/file.xlsx"], "file not found"),
    (["run", "--cases", "0"], "--cases must be at least 1"),
    (["run", "--case-size", "5000"], "a case needs 5000"),
    (["run", "--robot", "/no/robot.toml"], "robot file not found"),
    (["run", "--model", "cable+wobble"], "unknown model extension(s) 'wobble'; known: compliance"),
    (["run", "--fix", "dalpha7"], "--fix: no parameter named dalpha7"),
    (["diagnose", "--candidates", "cable,nope"], "--candidates: a model must start with 'cable'"),
])
def test_bad_input_gives_a_message_not_a_traceback(argv, message, capsys, tmp_path):
    assert main(argv + ["--out", str(tmp_path / "r"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_python_dash_m_bench_and_help():
    done = subprocess.run([sys.executable, "-m", "bench", "run", "--help"], capture_output=True, text=True)
    assert done.returncode == 0 and "--methods" in done.stdout and "--data" in done.stdout


@pytest.mark.slow
def test_table_then_report_rebuilds_the_same(tmp_path, capsys):
    out = tmp_path / "table"
    assert main(["table", "--methods", "lm,lm:mu0=1", "--cases", "3", "--reference", "lm",
                 "--out", str(out), "--quiet"]) == 0
    for name in ("table5.md", "table6.md", "table7.md", "friedman.md", "report.md",
                 "fig3.png", "fig4.png", "fig5.png", "fig3.svg", "fig4.svg", "fig5.svg"):
        assert (out / name).stat().st_size > 0, name
    first = (out / "report.md").read_text()
    (out / "report.md").unlink()
    (out / "fig4.png").unlink()
    assert main(["report", str(out), "--reference", "lm"]) == 0
    assert (out / "report.md").read_text() == first and (out / "fig4.png").stat().st_size > 0
    assert main(["report", str(tmp_path / "nothing-here")]) == 2
    assert "not a complete run folder" in capsys.readouterr().err


def test_jobs_give_the_same_records(tmp_path):
    """Cases in two worker processes: the same records as one process, apart from wall times."""
    argv = ["run", "--methods", "lm,pso,bipso,ekf-icmaes,ukf-vslm", "--cases", "2", "--quiet"]
    assert main(argv + ["--out", str(tmp_path / "one")]) == 0
    assert main(argv + ["--out", str(tmp_path / "two"), "--jobs", "2"]) == 0
    for name in ("records", "params", "traces", "residuals", "cases"):
        one = pd.read_csv(tmp_path / "one" / f"{name}.csv").drop(columns=["seconds"], errors="ignore")
        two = pd.read_csv(tmp_path / "two" / f"{name}.csv").drop(columns=["seconds"], errors="ignore")
        pd.testing.assert_frame_equal(one, two, check_exact=True)


@pytest.mark.skipif(sys.platform != "linux", reason="--jobs auto forks its workers on Linux only")
def test_jobs_auto_takes_the_cores_where_the_workers_fork_from_calbench(tmp_path):
    """``--jobs auto``, the default: the cores over ``--threads`` in a single-threaded process (the calbench
    command), one job in a process that runs a second thread (its workers would come from the fork server and
    import the harness themselves); a number as given. The run's env.json records the count it ran with."""
    code = textwrap.dedent("""
        import os, threading
        from bench.cli.options import resolved_jobs as _resolved_jobs
        cores = len(os.sched_getaffinity(0))
        print(_resolved_jobs("auto", 1) == cores, _resolved_jobs("auto", 2) == max(1, cores // 2),
              _resolved_jobs(3, 1) == 3)
        release = threading.Event()
        waiting = threading.Thread(target=release.wait)
        waiting.start()
        print(_resolved_jobs("auto", 1))
        release.set()
        waiting.join()
    """)
    printed = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert printed.split("\n")[:2] == ["True True True", "1"]
    out = tmp_path / "run"
    subprocess.run([sys.executable, "-m", "bench", "run", "--methods", "lm", "--cases", "2", "--quiet", "--out",
                    str(out)], capture_output=True, check=True)
    assert json.loads((out / "env.json").read_text())["jobs"] == len(os.sched_getaffinity(0))


def test_a_run_reads_no_checkpoint_back_that_it_computed(tmp_path, monkeypatch):
    """The cells a run computes (here or in its workers) go into the raw files as they are: a fresh run never
    reads a checkpoint back (a resumed one reads those of the cells it did not compute)."""
    from bench.storage.run_folder import CellStore

    def refuse(*args):
        raise AssertionError("a checkpoint was read back")

    monkeypatch.setattr(CellStore, "get", refuse)
    for jobs in ("1", "2"):
        assert main(["run", "--methods", "lm,pso", "--cases", "2", "--quiet", "--jobs", jobs, "--out",
                     str(tmp_path / jobs)]) == 0


def test_peers_command(tmp_path, capsys):
    out = tmp_path / "peers"
    assert main(["peers", "--pairs", "scipy-lm,scipy-trf", "--cases", "2", "--out", str(out), "--quiet"]) == 0
    assert (out / "peers.csv").stat().st_size > 0 and (out / "env.json").stat().st_size > 0
    table = (out / "peers.md").read_text()
    assert "| scipy-lm | lm |" in table and "| scipy-trf | lm |" in table
    assert json.loads((out / "env.json").read_text())["pairs"] == ["scipy-lm", "scipy-trf"]
    assert main(["peers", "--pairs", "nope", "--out", str(out), "--quiet"]) == 2
    assert "unknown pair(s) nope" in capsys.readouterr().err


def _robotcali_like(tmp_path, transform=None, name="data.csv"):
    """A small RobotCali-style CSV of the synthetic set (degrees, mm), optionally transformed."""
    import numpy as np

    from bench.data.datasets import synthetic_dataset

    data = synthetic_dataset(rows=200)
    frame = pd.DataFrame(np.degrees(data.q.numpy()), columns=[f"q{i + 1}" for i in range(6)])
    frame["L"] = data.lengths.numpy()
    if transform is not None:
        frame = transform(frame)
    path = tmp_path / name
    frame.to_csv(path, index=False)
    return path


@pytest.mark.parametrize("argv, message", [
    (["--methods", ""], "names no method"),
    (["--methods", "lm,lm"], "'lm' is given twice"),
    (["--methods", "lm:mu0=inf"], "setting mu0 must be a finite number"),
    (["--tol", "nan"], "tol (--tol) must be a finite number"),
    (["--case-size", "5"], "too few for 27 free parameters"),
    (["--threads", "0"], "--threads and --jobs must be at least 1"),
    (["--timeout", "-1"], "timeout (--timeout) must be a positive number"),
    (["--memory-limit", "lots"], "--memory-limit takes a number of GiB"),
    # each names its flag (issue 31: "Every message names the file, row, column or flag")
    (["--train-fraction", "1.5"], "with train fraction 1.5 (--train-fraction) leaves no training"),
    (["--stop", "budget", "--budget", "0"], "positive, finite budget (--budget), got 0"),
    (["--stop", "relative", "--rtol", "-1"], "rtol (--rtol) must be in [0, 1)"),
    (["--stop", "paper", "--max-iter", "0"], "max_iter (--max-iter) must be at least 1"),
])
def test_bad_settings_give_one_line_errors(argv, message, capsys, tmp_path):
    out = tmp_path / "r"
    assert main(["run", *argv, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not out.exists() and not (tmp_path / ".r.partial").exists()  # nothing half-written


@pytest.mark.parametrize("transform, extra, message", [
    (lambda f: f.assign(**{f"q{i}": np.radians(f[f"q{i}"]) for i in range(1, 7)}), [], "look like radians"),
    (lambda f: f.assign(L=f["L"] / 1000), [], "look like metres"),
    (lambda f: pd.concat([f, f]), [], "duplicate"),
    (lambda f: f.drop(columns=["q6"]), [], "q6"),
    (lambda f: f.assign(q7=0.0), [], "q7"),
], ids=["radians", "metres", "duplicates", "missing-joint", "extra-joint"])  # parts of files: test_red_team.py
def test_bad_data_gives_one_line_errors(transform, extra, message, capsys, tmp_path):
    path = _robotcali_like(tmp_path, transform)
    assert main(["run", "--data", str(path), "--methods", "lm", "--cases", "1", *extra, "--out",
                 str(tmp_path / "r"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert message in err and str(path) in err and "Traceback" not in err


def test_a_few_gross_lengths_are_named_and_kept(capsys, tmp_path):
    """Two rows 100 mm off (a slipped cable) are below the refusal share: a warning names them, the run goes on."""
    path = _robotcali_like(tmp_path, lambda f: f.assign(L=np.where(f.index.isin([3, 150]), f["L"] + 100, f["L"])))
    assert main(["run", "--data", str(path), "--methods", "lm", "--cases", "1", "--out", str(tmp_path / "r"),
                 "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "2 row(s) with a cable length more than 50 mm from the nominal model" in err
    assert "(data row 3)" in err and "(data row 150)" in err


@pytest.mark.parametrize("transform, flag", [
    (lambda f: f.assign(**{f"q{i}": np.radians(f[f"q{i}"]) for i in range(1, 7)}), ["--angle-unit", "rad"]),
    (lambda f: f.assign(L=f["L"] / 1000), ["--length-unit", "m"]),
    (lambda f: pd.concat([f, f]), ["--allow-duplicates"]),
], ids=["radians", "metres", "duplicates"])
def test_the_override_flags_read_what_the_user_means(transform, flag, tmp_path):
    path = _robotcali_like(tmp_path, transform)
    out = tmp_path / "r"
    assert main(["run", "--data", str(path), "--methods", "lm", "--cases", "1", *flag, "--out", str(out),
                 "--quiet"]) == 0
    records = pd.read_csv(out / "records.csv").set_index("method")
    assert records.loc["lm", "rmse"] < 0.2 < records.loc["before", "rmse"]


def test_run_with_repeats_writes_a_repeat_column_and_a_folder_that_validates(tmp_path):
    from bench.storage.run_folder import validate_run

    out = tmp_path / "run"
    assert main(["run", "--methods", "lm,pso", "--cases", "2", "--repeats", "2", "--out", str(out), "--quiet"]) == 0
    records = pd.read_csv(out / "records.csv")
    assert sorted(records.loc[records["method"] == "pso", "repeat"]) == [0, 0, 1, 1]
    assert list(records.loc[records["method"] == "lm", "repeat"]) == [0, 0]
    assert validate_run(out) == []
    manifest = json.loads((out / "run.json").read_text())
    assert manifest["repeats"] == 2 and manifest["repeated"] == ["pso"] and manifest["cells"] == 2 * (1 + 1 + 2)
    assert main(["report", str(out)]) == 0  # the tables read repeat 0
    table = pd.read_csv(out / "table6.csv").set_index("method")
    first = records[records["repeat"] == 0].groupby("method")["rmse"].mean()
    assert table.loc["pso", "rmse_mean"] == pytest.approx(first["pso"])
    (out / "records.csv").write_text(records[records["repeat"] == 0].to_csv(index=False))
    assert any("lacks 2 of the" in problem for problem in validate_run(out))


def test_version_is_the_installed_distributions(capsys):
    from importlib import metadata

    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"calbench {metadata.version('calbench')}"


def test_a_baseline_of_other_data_is_refused_before_the_run(tmp_path, robotcali_new, capsys):
    """``table --baseline``: the baseline must have run the same cases of the same data (its file's sha256, or the
    same synthetic set); another data file is refused at once, naming both."""
    base = tmp_path / "base"
    assert main(["run", "--methods", "lm", "--cases", "2", "--out", str(base), "--quiet"]) == 0
    capsys.readouterr()
    out = tmp_path / "table"
    argv = ["table", "--methods", "lm", "--cases", "2", "--rankings", "", "--baseline", str(base), "--out", str(out),
            "--quiet"]
    assert main([*argv, "--data", str(robotcali_new)]) == 2
    assert "ran on other data" in capsys.readouterr().err and not out.exists()
    assert main(argv) == 0  # the same synthetic cases
    assert (out / "baseline-records.csv").is_file()


def test_a_column_map_reads_a_file_named_as_its_instrument_names_it(capsys, tmp_path):
    """``--columns`` (issue 28): the joints named as a URDF names them and the length as ``dist``, mapped on the
    command line or by a TOML file, give the same records as the file in the format; a bad map says what is wrong."""
    names = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
             "wrist_3_joint"]
    plain = _robotcali_like(tmp_path)
    renamed = _robotcali_like(tmp_path, lambda f: f.rename(columns={**{f"q{i + 1}": n for i, n in enumerate(names)},
                                                                   "L": "dist"}), name="renamed.csv")
    pairs = ",".join(f"{n}=q{i + 1}" for i, n in enumerate(names)) + ",dist=L"
    mapping = tmp_path / "columns.toml"
    mapping.write_text("[columns]\n" + "".join(f'{n} = "q{i + 1}"\n' for i, n in enumerate(names)) + 'dist = "L"\n')
    argv = ["run", "--methods", "lm", "--cases", "1", "--quiet"]
    assert main([*argv, "--data", str(plain), "--out", str(tmp_path / "plain")]) == 0
    for label, given in (("pairs", pairs), ("file", str(mapping))):
        out = tmp_path / label
        assert main([*argv, "--data", str(renamed), "--columns", given, "--out", str(out)]) == 0
        records = [pd.read_csv(folder / "records.csv").set_index("method")["rmse"]
                   for folder in (out, tmp_path / "plain")]
        assert (records[0] - records[1]).abs().max() < 1e-12
    capsys.readouterr()
    for given, message in ((pairs.replace("dist=L", "distance=L"), "--columns names 'distance', which the file does "
                                                                   "not have"),
                           (pairs + ",dist=q1", "--columns maps two file columns to"),
                           ("dist", "--columns takes file=format pairs"),
                           ("dist=length", "which the format does not have")):
        assert main([*argv, "--data", str(renamed), "--columns", given, "--out", str(tmp_path / "bad")]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err
