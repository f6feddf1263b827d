"""A method registered from outside the package, through the entry-point group, runs in the harness."""

import sys
import textwrap

import pytest

import optimizers.registry as registry
from bench.cli.main import main
from optimizers import make, spec_name


@pytest.fixture
def third_party_distribution(tmp_path, monkeypatch):
    """A tiny installed distribution, ``calbench-demo-plugin``, whose entry point names its module."""
    (tmp_path / "demo_plugin.py").write_text(textwrap.dedent('''
        from dataclasses import dataclass
        import torch
        from optimizers import Progress, register

        @register("demo-coordinate-descent")
        @dataclass(frozen=True)
        class CoordinateDescent:
            """A third-party method: steps each parameter by +-step and keeps what helps."""
            step: float = 0.05

            def minimize(self, problem, x0, stop, generator):
                x = problem.clip(x0)
                progress = Progress(problem, stop, x)
                while True:
                    eye = torch.eye(problem.p, dtype=x.dtype) * self.step
                    candidates = problem.clip(torch.cat([x + eye, x - eye]))  # (2p, p)
                    losses = problem.loss(candidates)
                    best = int(losses.argmin())
                    if float(losses[best]) < progress.best_loss:
                        x = candidates[best]
                    if progress.record(x, float(problem.loss(x[None])[0])):
                        return progress.result()
    '''))
    dist = tmp_path / "calbench_demo_plugin-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: calbench-demo-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[calbench.optimizers]\ndemo-coordinate-descent = demo_plugin\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(registry, "_loaded", False)
    yield
    registry._REGISTRY.pop("demo-coordinate-descent", None)
    sys.modules.pop("demo_plugin", None)


def test_entry_point_method_runs_in_the_harness(third_party_distribution, tmp_path, capsys):
    assert "demo-coordinate-descent" in registry.available()
    out = tmp_path / "run"
    assert main(["run", "--methods", "demo-coordinate-descent,lm", "--cases", "1", "--out", str(out), "--quiet"]) == 0
    import pandas as pd
    records = pd.read_csv(out / "records.csv").set_index("method")
    assert records.loc["demo-coordinate-descent", "status"] != "failed"
    assert records.loc["demo-coordinate-descent", "rmse"] < records.loc["before", "rmse"]


def test_name_clash_raises():
    from dataclasses import dataclass

    with pytest.raises(ValueError, match="'lm' is already registered by optimizers.methods.lm"):
        @registry.register("lm")
        @dataclass(frozen=True)
        class Impostor:
            def minimize(self, problem, x0, stop, generator): ...


def test_register_rejects_non_frozen():
    from dataclasses import dataclass

    with pytest.raises(TypeError, match="must be a frozen dataclass"):
        @registry.register("test-mutable")
        @dataclass
        class Mutable:
            def minimize(self, problem, x0, stop, generator): ...


def test_unknown_name_lists_known():
    with pytest.raises(KeyError, match="known methods: .*lm"):
        make("no-such-method")


def test_cascade_spec_from_registered_parts():
    from optimizers import Cascade

    cascade = make("lm>lm:mu0=1")
    assert isinstance(cascade, Cascade) and cascade.second.mu0 == 1
    assert spec_name(cascade) == "lm>lm"
    with pytest.raises(ValueError, match="must be 'first>second'"):
        make("lm>")


@pytest.mark.parametrize("spec, message", [
    ("pso:swarm_size=abc", "setting swarm_size takes int values (default 100), got 'abc'"),
    ("pso:swarm_size=1.5", "setting swarm_size takes int values"),
    ("bipso:keep_velocity=1", "setting keep_velocity takes bool values"),
])
def test_settings_are_type_checked(spec, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        make(spec)


def test_settings_convert_ints_for_floats():
    assert make("pso:inertia=1").inertia == 1.0 and type(make("pso:inertia=1").inertia) is float
    assert make("bipso:chord=particle").chord == "particle"


@pytest.mark.parametrize("package, torch_free", [("optimizers", "optimizers.status, optimizers.stop"),
                                                 ("kinematics", "kinematics.robot, kinematics.roles")])
def test_the_package_exports_what_it_lists_and_loads_it_on_first_use(package, torch_free):
    """``optimizers`` and ``kinematics`` load their names lazily (PEP 562, :mod:`kinematics._lazy`): each of
    ``__all__`` resolves to the object its module defines, an unknown name is an AttributeError, and importing the
    torch-free modules (those a report in a figure worker reads) imports no torch (a fresh interpreter)."""
    import importlib
    import subprocess

    module = importlib.import_module(package)
    assert set(module.__all__) == set(module._WHERE)
    for name in module.__all__:
        assert getattr(module, name) is getattr(importlib.import_module(module._WHERE[name]), name)
    with pytest.raises(AttributeError, match="no attribute 'Nothing'"):
        module.Nothing  # noqa: B018
    check = f"import sys, {torch_free}; print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", check], capture_output=True, text=True).stdout.strip() == "False"


def test_a_plugin_that_changes_the_working_directory_moves_no_file(tmp_path, monkeypatch, capsys):
    """A method that calls ``os.chdir`` (issue 31): the run folder given as a relative path is written where it was
    meant, and ``--resume`` of it reads its checkpoints back, in one process (``--jobs 1``)."""
    import dataclasses
    import os

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()

    @registry.register("test-chdir")
    @dataclasses.dataclass(frozen=True)
    class ChangesDirectory:
        """lm, after moving the process to another folder."""

        def minimize(self, problem, x0, stop, generator):
            os.chdir(elsewhere)
            return make("lm").minimize(problem, x0, stop, generator)

    monkeypatch.chdir(tmp_path)
    try:
        argv = ["run", "--methods", "lm,test-chdir", "--cases", "2", "--jobs", "1", "--quiet", "--out", "runs/r"]
        assert main(argv) == 0
        monkeypatch.chdir(tmp_path)
        assert (tmp_path / "runs" / "r" / "records.csv").is_file() and not (elsewhere / "runs").exists()
        assert main([*argv, "--resume"]) == 0  # complete already: read back from where it is
        assert "holds this run complete already" in capsys.readouterr().err
    finally:
        registry._REGISTRY.pop("test-chdir", None)


def test_a_plugin_that_sets_the_counters_below_zero_fails_its_cells_and_the_run_completes(tmp_path):
    """A method that writes negative evaluation counters into the problem (issue 31): its cells fail with zero
    counts and a message, the other methods' cells are committed, and the folder validates."""
    import dataclasses

    import pandas as pd

    from bench.storage.run_folder import validate_run

    @registry.register("test-negative")
    @dataclasses.dataclass(frozen=True)
    class NegativeCounts:
        """lm, then counters set below zero."""

        def minimize(self, problem, x0, stop, generator):
            result = make("lm").minimize(problem, x0, stop, generator)
            problem.counts.residuals = -7
            return result

    try:
        out = tmp_path / "r"
        main(["run", "--methods", "lm,test-negative", "--cases", "2", "--jobs", "1", "--quiet", "--out", str(out)])
        assert validate_run(out) == []
        records = pd.read_csv(out / "records.csv").set_index("method")
        mine = records.loc["test-negative"]
        assert (mine["status"] == "failed").all() and (mine["residual_evals"] == 0).all()
        assert mine["message"].str.contains("below zero (residuals -7)", regex=False).all()
        assert (records.loc["lm", "status"] != "failed").all()
    finally:
        registry._REGISTRY.pop("test-negative", None)
