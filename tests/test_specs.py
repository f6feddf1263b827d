"""Method specs and method lists: the form ``calbench methods`` prints, refused settings and lists."""

import ast
from pathlib import Path

import pytest

from optimizers import Cascade, available, make, paper_methods, parse_methods, spec_name

OPTIMIZERS = Path(__file__).resolve().parents[1] / "optimizers"


def test_paper_and_all():
    assert parse_methods("paper") == paper_methods() and len(paper_methods()) == 9
    everything = parse_methods(" all ")
    assert everything[:9] == paper_methods() and set(everything) == set(available())


def test_commas_inside_one_methods_settings_continue_it():
    assert parse_methods("pso:swarm_size=20,inertia=0.5") == ["pso:swarm_size=20,inertia=0.5"]
    pso = make("pso:swarm_size=20,inertia=0.5")
    assert (pso.swarm_size, pso.inertia) == (20, 0.5)
    assert parse_methods("lm,pso:swarm_size=20,inertia=0.5,amlm") == ["lm", "pso:swarm_size=20,inertia=0.5", "amlm"]
    assert parse_methods("lm:mu0=2,max_retries=3>pso:inertia=0.5,social=1.0,amlm") == [
        "lm:mu0=2,max_retries=3>pso:inertia=0.5,social=1.0", "amlm"]


def test_spaces_around_separators_are_dropped():
    assert parse_methods(" lm > bipso , pso : swarm_size = 20 ") == ["lm>bipso", "pso:swarm_size=20"]


@pytest.mark.parametrize("text", ["", " , ", ",,"])
def test_an_empty_list_is_refused(text):
    with pytest.raises(ValueError, match="names no method"):
        parse_methods(text)


@pytest.mark.parametrize("text, named", [
    ("lm,lm", "method 'lm' is given twice"),
    ("lm, amlm ,lm ", "method 'lm' is given twice"),
    ("lm>bipso,lm > bipso", "method 'lm>bipso' is given twice"),
    ("pso,pso:swarm_size=100", "methods 'pso' and 'pso:swarm_size=100' configure the same optimizer"),
])
def test_the_same_method_twice_is_refused(text, named):
    with pytest.raises(ValueError, match=named):
        parse_methods(text)


def test_a_setting_without_a_method_is_refused():
    with pytest.raises(ValueError, match="setting 'mu0=1' follows no method with settings"):
        parse_methods("lm,mu0=1")
    with pytest.raises(ValueError, match="setting 'inertia=0.5' follows no method with settings"):
        parse_methods("lm:mu0=1>pso,inertia=0.5")


def test_each_spec_is_checked():
    with pytest.raises(KeyError, match="unknown method 'nope'"):
        parse_methods("lm,nope")
    with pytest.raises(ValueError, match="method 'pso': bad setting 'swarm=20'"):
        parse_methods("amlm,pso:swarm_size=20,swarm=20")


@pytest.mark.parametrize("spec, setting", [
    ("lm:mu0=inf", "mu0"), ("lm:mu0=nan", "mu0"), ("lm:mu0=-inf", "mu0"), ("lm:mu0=1e400", "mu0"),
    ("pso:swarm_size=20,inertia=nan", "inertia"),
])
def test_non_finite_float_settings_are_refused(spec, setting):
    method = spec.partition(":")[0]
    with pytest.raises(ValueError, match=f"method '{method}': setting {setting} must be a finite number"):
        parse_methods(spec)


def test_settings_that_take_no_scalar_or_a_typed_none():
    with pytest.raises(ValueError, match="method 'amlm-bipso': setting first cannot be set in a spec"):
        make("amlm-bipso:first=lm")
    assert make("icmaes:population=20").population == 20  # int | None = None takes ints
    with pytest.raises(ValueError, match="setting population takes int values"):
        make("icmaes:population=1.5")


def test_cascade_names_compose_without_the_registry():
    cascade = Cascade(make("lm"), make("bipso"))
    assert cascade.name == spec_name(cascade) == "lm>bipso"
    assert spec_name(make("amlm-bipso")) == "amlm-bipso" and spec_name(make("lm:mu0=1")) == "lm"


def test_registry_and_cascade_know_nothing_of_specs():
    """The import cycle stays broken: spec -> registry, spec -> cascade, never back."""
    for module, forbidden in (("registry", {"optimizers.spec", "optimizers.cascade"}),
                              ("cascade", {"optimizers.spec", "optimizers.registry"})):
        tree = ast.parse((OPTIMIZERS / f"{module}.py").read_text())
        imported = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
        imported |= {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
        assert not imported & forbidden, f"optimizers/{module}.py imports {imported & forbidden}"
