"""One torch path: no code that mirrors another library's rounding, and no test that compares two implementations
bit for bit (DESIGN.md, "One implementation per kernel"; results are robust to rounding, not bit-exact across
Intel and AMD machines)."""

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("kinematics", "optimizers", "bench")

SYSTEM_CALLS = {"bench/storage/run_folder.py": {"renameat2"}, "bench/experiment/processes.py": {"prctl", "mallopt"},
                "optimizers/limits.py": {"prctl"}}
"""The modules that may load a C library through ctypes, and the libc functions they may call: system calls, and
glibc's allocator settings (``mallopt``, :func:`bench.experiment.processes.tune_allocator`)."""
INTERPRETER_CALLS = {"optimizers/limits.py": {"PyThreadState_SetAsyncExc"}}
"""The modules that may call CPython's own API through ``ctypes.pythonapi`` (no library is loaded), and what: the
time limit's watchdog raising in the method's thread."""
MEASURING_STICK = "bench/performance/ceiling.py"
"""The one C source the package holds: ``calbench throughput``'s ceiling, which no result runs through."""

TWO_IMPLEMENTATIONS = re.compile(r"bit for bit|bit-for-bit|\bin c\b|the c (step|path|posterior|kernel)|native|"
                                 r"mirror|the same doubles|on and off", re.IGNORECASE)
"""What a test says when it compares two implementations of one computation."""


def sources(*folders: str) -> dict[str, str]:
    return {str(path.relative_to(ROOT)): path.read_text() for folder in folders
            for path in sorted((ROOT / folder).rglob("*.py"))}


def test_no_c_is_compiled_or_loaded_but_the_measuring_stick_and_system_calls():
    for name, text in sources(*PACKAGES).items():
        if name == MEASURING_STICK:
            continue
        assert "CALBENCH_NATIVE" not in text, name
        assert not re.search(r"#include|\bdgemm_|\bdgetrf_|\bvmdCos", text), f"{name} holds C or calls MKL"
        if "ctypes" in text:
            assert name in SYSTEM_CALLS, f"{name} loads a C library"
            called = set(re.findall(r"libc\.(\w+)|CDLL\([^)]*\)\.(\w+)", text))
            names = {part for pair in called for part in pair if part}
            assert names and names <= SYSTEM_CALLS[name], f"{name} calls {names}"
            interpreter = set(re.findall(r"pythonapi\.(\w+)", text))
            assert interpreter <= INTERPRETER_CALLS.get(name, set()), f"{name} calls {interpreter} of CPython"
    assert not (ROOT / "setup.py").exists(), "the install compiles nothing: pyproject.toml alone builds calbench"


def compares_two_implementations_bit_for_bit(text: str, node: ast.FunctionDef) -> bool:
    """Whether the test ``node`` of the module ``text`` says it compares two implementations and uses
    ``torch.equal``."""
    said = node.name.replace("_", " ") + " " + (ast.get_docstring(node) or "")
    return bool(TWO_IMPLEMENTATIONS.search(said)) and "torch.equal" in (ast.get_source_segment(text, node) or "")


def test_no_test_compares_two_implementations_with_torch_equal():
    """``torch.equal`` (and ``==`` on float tensors) is for one implementation run twice (seeded determinism,
    the same command giving identical records) or for inputs left untouched; two implementations are compared
    at a stated tolerance (``torch.testing.assert_close``). A test whose name or docstring says it compares two
    implementations must not use ``torch.equal``."""
    offenders = []
    checked = {**sources("tests"), "optimizers/testing.py": (ROOT / "optimizers/testing.py").read_text()}
    checked.pop("tests/test_one_torch_path.py")  # this module's own example of what it refuses
    for name, text in checked.items():
        for node in ast.walk(ast.parse(text)):
            if not isinstance(node, ast.FunctionDef) or not node.name.startswith("test"):
                continue
            if compares_two_implementations_bit_for_bit(text, node):
                offenders.append(f"{name}::{node.name}")
    assert offenders == []


def test_the_guard_catches_a_bit_for_bit_comparison():
    """The check above is not vacuous: the kind of test this issue removed is found."""
    text = 'def test_the_c_step_is_the_torch_step_bit_for_bit():\n    assert torch.equal(a, b)\n'
    node = ast.parse(text).body[0]
    assert isinstance(node, ast.FunctionDef) and compares_two_implementations_bit_for_bit(text, node)
    same_twice = 'def test_seeded_determinism():\n    assert torch.equal(a, b)\n'
    other = ast.parse(same_twice).body[0]
    assert isinstance(other, ast.FunctionDef) and not compares_two_implementations_bit_for_bit(same_twice, other)
