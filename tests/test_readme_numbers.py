"""results/README.md is generated: ``bench.reporting.readme_numbers`` fills the template results/README.in.md with
numbers computed from the committed files under results/, and the committed page is what it writes."""

import json
import os
import shutil
import string

import pandas as pd
import pytest

from bench.reporting import readme_numbers
from bench.reporting.readme_numbers import PAGE, RESULTS, TEMPLATE, Span


def test_the_committed_page_holds_the_numbers_of_the_committed_runs():
    diff = readme_numbers.difference(RESULTS)
    assert diff == "", f"results/README.md is stale: python -m bench.reporting.readme_numbers --write\n{diff[:4000]}"


@pytest.fixture
def results_copy(tmp_path):
    """A copy of results/ whose files link to the committed ones; the page and the template are real copies, so
    nothing written into the copy can reach the committed files (``editable`` makes a linked file a real copy)."""
    root = tmp_path / "results"
    shutil.copytree(RESULTS, root, copy_function=os.symlink, ignore=shutil.ignore_patterns("runs"))

    def editable(relative: str):
        path = root / relative
        text = path.read_text()
        path.unlink()
        path.write_text(text)
        return path

    for name in (PAGE, TEMPLATE):
        editable(name)
    return root, editable


@pytest.mark.slow
def test_a_changed_run_changes_the_page_and_the_check_fails(results_copy, capsys):
    """The nominal model's validation RMSE in one run folder's records, and a wall time in its env.json: the page
    quotes what the files hold, and ``--check`` names the difference."""
    root, editable = results_copy
    records = editable("reference/robotcali-new/records.csv")
    frame = pd.read_csv(records)
    frame.loc[frame["method"] == "before", "rmse"] *= 2
    frame.to_csv(records, index=False)
    env = editable("reference/robotcali-new/env.json")
    env.write_text(json.dumps({**json.loads(env.read_text()), "seconds": 123.4}))
    assert readme_numbers.main(["--check", "--root", str(root)]) == 1
    diff = capsys.readouterr().out
    before = frame[(frame["method"] == "before") & (frame["stop_rule"] == "paper") & (frame["repeat"] == 0)]["rmse"]
    assert f"+  validation RMSE of {before.mean():.3f} mm;" in diff
    assert "| 123.4 s |" in diff
    assert readme_numbers.main(["--write", "--root", str(root)]) == 0
    assert readme_numbers.main(["--check", "--root", str(root)]) == 0
    assert (RESULTS / PAGE).read_text() != (root / PAGE).read_text()


@pytest.fixture(scope="module")
def committed_values():
    return readme_numbers.values(RESULTS)


def test_every_value_of_a_section_is_on_the_page_and_every_field_has_a_value(committed_values):
    """No number is computed for nothing; a field the sections do not give fails the rendering."""
    fields = {name for _, name, _, _ in string.Formatter().parse((RESULTS / TEMPLATE).read_text()) if name}
    quoted = {".".join(name.split("[")[0].split(".")[:2]) for name in fields}
    computed = {f"{section}.{key}" for section, values in committed_values.items() for key in vars(values)}
    assert computed - quoted == set()
    assert quoted - computed == set()
    with pytest.raises(AttributeError):
        readme_numbers._Formatter().vformat("{paper.no_such_number:.3f}", (), committed_values)


def test_spans_minus_signs_and_exponents_are_formatted_for_reading():
    formatter = readme_numbers._Formatter()
    assert format(Span([2.0649, 2.1674, 2.1]), ".3f") == "2.065–2.167"
    assert format(Span([0.0581, 0.0593]), ".2f") == "0.06"  # both ends read the same: one number
    assert formatter.format("{x!m:.1f} {y!m:+.3f} {z:.1e} {p:.0e}", x=-26.1, y=-0.16, z=2.1e5, p=3.97e-150) == \
        "−26.1 −0.160 2.1e5 4e-150"
    assert formatter.format("{s}", s="--tol 1e+05") == "--tol 1e+05"  # text is left as it is
