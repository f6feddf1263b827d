"""Safe paths (issue 31): a sweep's name is a plain folder name, calbench follows no link for its lock and staging
files and writes none of them outside --out's parent, and --force names the files calbench did not write before it
removes them (--force-foreign removes them as well)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from bench.cli.commands.sweep import named_folder
from bench.cli.main import main
from bench.storage.foreign import foreign_files
from bench.storage.run_folder import validate_run
from bench.sweeps.spec import SweepError, load_sweep

ROOT = Path(__file__).resolve().parents[1]
RUN = ["run", "--data", "synthetic", "--methods", "lm", "--cases", "1", "--quiet"]
CALIBRATE = ["calibrate", "--method", "lm", "--max-iter", "3"]
LINKED = "is a symbolic link; calbench does not follow links for its lock and staging files; remove it"


def refused(capsys, *needles: str) -> str:
    """stderr of a refused command: one line, calbench's error, no traceback, holding every needle."""
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("calbench: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def tree(folder: Path) -> dict[str, str]:
    """Every path under ``folder`` (links not followed) with a file's text or a link's target."""
    found = {}
    for root, dirs, files in os.walk(folder):
        for name in dirs + files:
            path = Path(root) / name
            found[str(path.relative_to(folder))] = (f"-> {os.readlink(path)}" if path.is_symlink()
                                                    else path.read_text() if path.is_file() else "/")
    return found


@pytest.fixture(scope="module")
def complete_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("complete") / "run"
    assert main([*RUN, "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def calibration(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("calibration") / "cal"
    assert main([*CALIBRATE, "--out", str(out)]) == 0
    return out


def copy_of(folder: Path, tmp_path: Path, name: str = "run") -> Path:
    out = tmp_path / name
    shutil.copytree(folder, out)
    return out


# --- a sweep's name ------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["../escape", "/tmp/calbench-absolute-sweep", "a/b", "a\\\\b", ".", "..", "x..y",
                                  "tab\\there", "nul\\u0000here", "-dash", ""])
def test_a_sweep_name_that_is_no_plain_folder_name_is_refused(tmp_path, monkeypatch, capsys, name):
    work = tmp_path / "work"
    work.mkdir()
    sweep = work / "sweep.toml"
    sweep.write_text(f'name = "{name}"\ndata = ["synthetic"]\nmethods = ["lm"]\nseeds = 1\n')
    monkeypatch.chdir(work)
    before = os.path.exists("/tmp/calbench-absolute-sweep")
    assert main(["sweep", str(sweep), "--quiet", "--no-report", "--jobs", "1"]) == 2
    refused(capsys, f"{sweep}: name takes a plain folder name", "letters, digits")
    assert tree(tmp_path) == {"work": "/", "work/sweep.toml": sweep.read_text()}  # nothing in or beside results/
    assert os.path.exists("/tmp/calbench-absolute-sweep") == before


def test_a_plain_sweep_name_is_kept(tmp_path):
    sweep = tmp_path / "sweep.toml"
    sweep.write_text('name = "size noise_v1.2-b"\ndata = ["synthetic"]\nmethods = ["lm"]\nseeds = 1\n')
    assert load_sweep(sweep).name == "size noise_v1.2-b"
    (tmp_path / "my sweep+1.toml").write_text(sweep.read_text().replace('name = "size noise_v1.2-b"\n', ""))
    with pytest.raises(SweepError, match="name takes a plain folder name"):  # the default name, the file's stem
        load_sweep(tmp_path / "my sweep+1.toml")


@pytest.mark.parametrize("name", ["../escape", "/etc", "a/b", ".", "..", ""])
def test_the_default_sweep_folder_stays_in_its_parent_whatever_the_name(tmp_path, name):
    """Defence in depth: the folder calbench derives from a name is checked too (``load_sweep`` refuses the name)."""
    with pytest.raises(SweepError, match="outside"):
        named_folder(name, tmp_path / "results" / "sweeps")
    assert named_folder("size-noise", tmp_path / "results" / "sweeps") == tmp_path / "results" / "sweeps" / "size-noise"


# --- the lock and the staging folder -------------------------------------------------------------


@pytest.mark.parametrize("dangling", [False, True])
def test_a_lock_that_is_a_link_is_refused_and_its_target_untouched(tmp_path, capsys, dangling):
    target = tmp_path / "elsewhere" / "precious.txt"
    if not dangling:
        target.parent.mkdir()
        target.write_text("keep me")
    (tmp_path / ".run.lock").symlink_to(target)
    assert main([*RUN, "--out", str(tmp_path / "run")]) == 2
    refused(capsys, f"{tmp_path / '.run.lock'} {LINKED}")
    assert not (tmp_path / "run").exists() and not (tmp_path / ".run.partial").exists()
    if dangling:
        assert not target.parent.exists()  # O_NOFOLLOW: the link's target is not created
    else:
        assert target.read_text() == "keep me"


@pytest.mark.parametrize("out", ["/", "ends-in/.."])
def test_an_out_with_no_name_of_its_own_is_refused_before_any_file(tmp_path, monkeypatch, capsys, out):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "ends-in").mkdir()
    before = sorted(os.listdir("/"))
    assert main([*RUN, "--out", out]) == 2
    refused(capsys, f"--out {out} is", "give a folder with a name of its own")
    assert sorted(os.listdir("/")) == before  # no /..lock, no /..partial
    assert tree(tmp_path) == {"ends-in": "/"}


def test_calibrate_refuses_an_out_that_is_a_filesystem_root(capsys):
    before = sorted(os.listdir("/"))
    assert main([*CALIBRATE, "--out", "/"]) == 2
    refused(capsys, "--out / is a filesystem root")
    assert sorted(os.listdir("/")) == before


@pytest.mark.parametrize("force", [[], ["--force"], ["--resume"]])
def test_a_staging_folder_that_is_a_link_is_refused_and_its_target_untouched(tmp_path, capsys, force):
    elsewhere = tmp_path / "elsewhere"
    (elsewhere / "cells").mkdir(parents=True)
    (elsewhere / "thesis.tex").write_text("keep me")
    (tmp_path / ".run.partial").symlink_to(elsewhere)
    assert main([*RUN, "--out", str(tmp_path / "run"), *force]) == 2
    refused(capsys, f"{tmp_path / '.run.partial'} {LINKED}")
    assert tree(elsewhere) == {"cells": "/", "thesis.tex": "keep me"}
    assert not (tmp_path / "run").exists() and not (tmp_path / ".run.lock").exists()


def test_calibrate_refuses_a_staging_folder_that_is_a_link_before_the_fit(tmp_path, capsys):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "thesis.tex").write_text("keep me")
    (tmp_path / ".cal.partial").symlink_to(elsewhere)
    assert main([*CALIBRATE, "--out", str(tmp_path / "cal"), "--force"]) == 2
    refused(capsys, f"{tmp_path / '.cal.partial'} {LINKED}")
    assert tree(elsewhere) == {"thesis.tex": "keep me"}
    assert sorted(p.name for p in tmp_path.iterdir()) == [".cal.partial", "elsewhere"]


# --- --force and the files calbench did not write ------------------------------------------------


def test_force_over_a_complete_run_with_its_companions_needs_no_force_foreign(complete_run, tmp_path, capsys):
    """A run's files (those its run.json lists), a companion run folder inside (a table's sessions/ and wide-box/),
    a companion's leftover staging folder and a kill's temporary file are calbench's own."""
    out = copy_of(complete_run, tmp_path)
    shutil.copytree(complete_run, out / "sessions")
    shutil.copytree(complete_run, out / ".wide-box.partial")
    (out / ".records.csv.abcd1234.tmp").write_text("half")  # write_atomically's, killed
    (out / "report.md.part").write_text("half")
    assert foreign_files(out) == []
    assert main([*RUN, "--out", str(out), "--force"]) == 0
    assert validate_run(out) == [] and not (out / "sessions").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # no staging folder, no lock left


def test_the_reference_runs_hold_no_foreign_file_even_as_staging_folders(tmp_path):
    """Every file of the committed runs (tables, figures, report, companions, the copies of --diagnosis and
    --baseline) is calbench's by its run.json, and by its name alone in a staging folder, which has no list yet."""
    folders = sorted(p.parent for p in (ROOT / "results" / "reference").glob("*/run.json"))
    assert folders
    for folder in folders:
        assert foreign_files(folder) == [], folder
        staged = copy_of(folder, tmp_path, f".{folder.name}.partial")
        for manifest in staged.rglob("run.json"):
            manifest.write_text(json.dumps({"format": 1, "complete": False}))
        assert foreign_files(staged) == [], folder


def test_force_names_the_foreign_files_and_force_foreign_removes_them(complete_run, tmp_path, capsys):
    out = copy_of(complete_run, tmp_path)
    (out / "notes.txt").write_text("keep me")
    (out / "data" / "deep").mkdir(parents=True)
    (out / "data" / "deep" / "raw.csv").write_text("1,2")
    (out / "link.csv").symlink_to(tmp_path / "outside.csv")
    (tmp_path / "outside.csv").write_text("keep me too")
    (out / "empty").mkdir()
    before = tree(out)
    assert main([*RUN, "--out", str(out), "--force"]) == 2
    refused(capsys, f"--out {out} holds 4 file(s) that calbench did not write (data/deep/raw.csv, empty/, link.csv, "
                    f"notes.txt)", "pass --force-foreign to remove them as well")
    assert tree(out) == before and not (tmp_path / ".run.partial").exists()
    assert main([*RUN, "--out", str(out), "--force-foreign"]) == 0
    assert foreign_files(out) == [] and validate_run(out) == []
    assert (tmp_path / "outside.csv").read_text() == "keep me too"  # the link went, not its target


def test_force_lists_five_foreign_files_and_counts_the_rest(complete_run, tmp_path, capsys):
    out = copy_of(complete_run, tmp_path)
    for k in range(7):
        (out / f"mine{k}.txt").write_text("x")
    assert main([*RUN, "--out", str(out), "--force"]) == 2
    line = refused(capsys, "holds 7 file(s)", "mine0.txt, mine1.txt, mine2.txt, mine3.txt, mine4.txt and 2 more")
    assert "mine5.txt" not in line


def test_force_names_the_foreign_files_of_an_interrupted_run(tmp_path, capsys):
    staging = tmp_path / ".run.partial"
    (staging / "cells").mkdir(parents=True)
    (staging / "cells" / "case00000-paper-0123456789abcdef.json").write_text("{}")  # a checkpoint: calbench's
    (staging / "cells" / "mine.json").write_text("{}")
    (staging / "notes.txt").write_text("keep me")
    assert main([*RUN, "--out", str(tmp_path / "run"), "--force"]) == 2
    refused(capsys, f"the interrupted run {staging} holds 2 file(s) that calbench did not write (cells/mine.json, "
                    f"notes.txt)", "--force-foreign")
    assert (staging / "notes.txt").read_text() == "keep me" and not (tmp_path / "run").exists()
    assert main([*RUN, "--out", str(tmp_path / "run"), "--force", "--force-foreign"]) == 0
    assert validate_run(tmp_path / "run") == [] and not staging.exists()


def test_calibrate_force_names_the_foreign_files(calibration, tmp_path, capsys):
    out = copy_of(calibration, tmp_path, "cal")
    (out / "notes.txt").write_text("keep me")
    assert main([*CALIBRATE, "--out", str(out), "--force"]) == 2
    refused(capsys, f"--out {out} holds 1 file(s) that calbench did not write (notes.txt)", "--force-foreign")
    assert (out / "notes.txt").read_text() == "keep me"
    assert main([*CALIBRATE, "--out", str(out), "--force-foreign"]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in calibration.iterdir())
    staging = tmp_path / ".cal.partial"  # a leftover staging folder is discarded, its own files only
    staging.mkdir()
    (staging / "calibration.json").write_text("{}")
    (staging / "mine.txt").write_text("keep me")
    assert main([*CALIBRATE, "--out", str(out), "--force"]) == 2
    refused(capsys, f"the staging folder {staging} holds 1 file(s) that calbench did not write (mine.txt)")
    assert (staging / "mine.txt").read_text() == "keep me"


def test_table_force_names_the_foreign_files_before_any_computation(complete_run, tmp_path, capsys):
    out = copy_of(complete_run, tmp_path)
    (out / "notes.txt").write_text("keep me")
    (out / "thesis.pdf.part").write_text("a download")
    assert main(["table", "--data", "synthetic", "--methods", "lm", "--cases", "1", "--rankings", "", "--quiet",
                 "--out", str(out), "--force"]) == 2
    refused(capsys, f"--out {out} holds 2 file(s) that calbench did not write (notes.txt, thesis.pdf.part)",
            "--force-foreign")
    assert (out / "notes.txt").read_text() == "keep me" and not (tmp_path / ".run.partial").exists()
