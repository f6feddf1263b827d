"""The layout: the import contracts of pyproject.toml hold, no module imports itself back through others, and the
three top-level packages belong to calbench alone."""

from __future__ import annotations

import importlib.metadata
import subprocess
import sys
from pathlib import Path

import grimp
import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("bench", "optimizers", "kinematics")


def test_the_import_contracts_hold():
    """``lint-imports`` (import-linter, the contracts in pyproject.toml): the CLI above the bench's parts, the bench
    above optimizers above kinematics, the loaders above the models inside kinematics, and the reports never
    importing the harness. Imports inside functions count."""
    done = subprocess.run([sys.executable, "-c", "from importlinter.cli import lint_imports_command; "
                                                 "lint_imports_command()"],
                          cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]
    assert "BROKEN" not in done.stdout and done.stdout.count("KEPT") == 3


def cycles(graph: grimp.ImportGraph) -> list[list[str]]:
    """The import cycles of ``graph`` (each as the strongly connected modules, Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(module: str) -> None:
        index[module] = low[module] = len(index)
        stack.append(module)
        for imported in graph.find_modules_directly_imported_by(module):
            if imported not in index:
                visit(imported)
                low[module] = min(low[module], low[imported])
            elif imported in stack:
                low[module] = min(low[module], index[imported])
        if low[module] == index[module]:
            component = []
            while True:
                member = stack.pop()
                component.append(member)
                if member == module:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for module in sorted(graph.modules):
        if module not in index:
            visit(module)
    return found


def test_no_module_imports_itself_back():
    """No import cycle among calbench's modules, imports inside functions included (the loaders of
    kinematics.loaders sit above robot, chain and urdf)."""
    graph = grimp.build_graph(*PACKAGES)
    assert cycles(graph) == []


def test_the_cycle_finder_finds_a_cycle():
    graph = grimp.ImportGraph()
    for a, b in (("p.a", "p.b"), ("p.b", "p.c"), ("p.c", "p.a"), ("p.c", "p.d")):
        graph.add_import(importer=a, imported=b)
    assert cycles(graph) == [["p.a", "p.b", "p.c"]]


def test_the_top_level_packages_are_calbench_s_alone():
    """``bench``, ``optimizers`` and ``kinematics`` are also names of PyPI distributions: installed, each maps to
    calbench only."""
    owners = importlib.metadata.packages_distributions()
    for package in PACKAGES:
        assert {name.lower() for name in owners.get(package, [])} == {"calbench"}, package  # an egg-info may add a copy


def test_another_distribution_of_a_package_name_is_refused_at_import(tmp_path, monkeypatch):
    """A distribution called ``optimizers`` (not calbench) on the path: the check that runs at import names it."""
    from kinematics._distribution import check_distribution

    dist = tmp_path / "optimizers-9.9.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: optimizers\nVersion: 9.9\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ImportError, match="'optimizers' 9.9 also provides a top-level package 'optimizers'"):
        check_distribution("optimizers")
    check_distribution("bench")  # calbench's own


MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 60


def test_modules_and_functions_of_bench_stay_readable():
    """No module of bench/ over 600 lines and no function over 60 (docstring included): a newcomer reads one at a
    time (the layout issue's bar)."""
    import ast

    too_long = []
    for path in sorted((ROOT / "bench").rglob("*.py")):
        text = path.read_text()
        if text.count("\n") > MAX_MODULE_LINES:
            too_long.append(f"{path.relative_to(ROOT)}: {text.count(chr(10))} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    too_long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}: {length} lines")
    assert too_long == []


def test_only_the_cli_prints():
    """The library logs (``logging``, a NullHandler on ``bench``) and warns; printing is the CLI's (bench/cli/)."""
    import ast

    printing = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            if path.is_relative_to(ROOT / "bench" / "cli"):
                continue
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "print":
                    printing.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert printing == []


def test_the_cli_shows_the_library_s_log_on_stderr(capsys):
    import logging

    from bench.cli.main import show_logs

    show_logs()
    show_logs()  # once per process
    logging.getLogger("bench.sweeps.runner").info("resuming: %d of %d cells are done", 2, 5)
    assert capsys.readouterr().err == "resuming: 2 of 5 cells are done\n"


def test_every_tuning_page_a_docstring_names_exists():
    import re

    named = {match for path in (ROOT / "optimizers").rglob("*.py")
             for match in re.findall(r"docs/methods/[\w-]+\.md", path.read_text())}
    assert named and all((ROOT / page).is_file() for page in named), sorted(named)


def part_of_an_import(line: str) -> bool:
    """Whether ``line`` is an import or a line of a parenthesised one (``    name,`` or ``)``)."""
    text = line.strip()
    return text.startswith(("from ", "import ", ")")) or (bool(text) and not text.startswith("#")
                                                          and text.endswith(","))


def test_every_import_inside_a_function_says_why_it_is_deferred():
    """An import inside a function defers an optional dependency or a heavy module from a process that must start
    without it (--help without torch, a figure worker without torch, the cells without scipy.stats); the block of
    such imports follows a ``# deferred: <why>`` line. Everything else is imported at the top."""
    import ast

    unexplained = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            lines = path.read_text().split("\n")
            for node in ast.walk(ast.parse("\n".join(lines))):
                if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    continue
                for sub in ast.walk(node):
                    if isinstance(sub, (ast.Import, ast.ImportFrom)):
                        above = sub.lineno - 2
                        while above >= 0 and part_of_an_import(lines[above]):
                            above -= 1
                        if above < 0 or not lines[above].strip().startswith("# deferred: "):
                            unexplained.append(f"{path.relative_to(ROOT)}:{sub.lineno} {ast.unparse(sub)}")
    assert unexplained == []
