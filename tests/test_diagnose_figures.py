"""``calbench diagnose``'s figures are readable at report size (issue 32, item 6): small multiples one panel per
joint on one residual axis, about 3:2, no text under 9 pt at a width a report shows at its own size, tick labels
apart; a figure's files are rewritten only when its content changes, so the committed diagnose folders drawn again
leave git clean."""

from __future__ import annotations

import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.text import Text

from bench.reporting.diagnose_figures import (
    MIN_FONT_PT,
    binned_medians,
    figure_residual_joints,
    figure_residual_order,
    session_runs,
)
from bench.reporting.figure_files import DPI, png_chunks, save, stamp_of, stamped
from bench.tasks.diagnose_figures import rebuild

REFERENCE = Path(__file__).resolve().parents[1] / "results" / "reference"
DIAGNOSED = ("diagnose-robotcali-130", "diagnose-robotcali-new")
REPORT_WIDTH_IN = 10.0  # a report shows ~800–1000 px: a figure this wide or less keeps its text near its set size


def _data(n=240, joints=6, seed=0):
    rng = np.random.default_rng(seed)
    angles = rng.uniform(-90.0, 90.0, (n, joints))
    residuals = 0.3 * rng.standard_normal(n) + 0.01 * angles[:, -1]  # structure against the last joint
    sessions = tuple(f"run {k // 40}" for k in range(n))
    return residuals, angles, rng.uniform(300.0, 600.0, n), sessions


def _joints():
    residuals, angles, lengths, _ = _data()
    return figure_residual_joints(residuals, angles, lengths, "planted: residuals against each joint and the length")


def _order():
    residuals, _, _, sessions = _data()
    return figure_residual_order(residuals, sessions, "planted: residuals of the model against the sample order")


def _pixels(fig) -> tuple[float, float]:
    width, height = fig.get_size_inches()
    return width * DPI, height * DPI


@pytest.mark.parametrize("draw", [_joints, _order], ids=["joints", "order"])
def test_a_diagnose_figure_is_about_3_to_2_and_no_wider_than_a_report_shows(draw):
    fig = draw()
    width, height = _pixels(fig)
    assert width <= 2400 and 1.0 <= width / height <= 2.0
    assert fig.get_size_inches()[0] <= REPORT_WIDTH_IN


@pytest.mark.parametrize("draw", [_joints, _order], ids=["joints", "order"])
def test_no_text_is_under_9_pt_and_no_tick_labels_overlap(draw):
    fig = draw()
    renderer = FigureCanvasAgg(fig).get_renderer()
    fig.draw(renderer)
    texts = [t for t in fig.findobj(Text) if t.get_visible() and t.get_text().strip()]
    assert texts and min(t.get_fontsize() for t in texts) >= MIN_FONT_PT
    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            boxes = [t.get_window_extent(renderer) for t in axis.get_ticklabels()
                     if t.get_visible() and t.get_text() and ax.get_visible()]
            for a, b in zip(boxes, boxes[1:]):
                assert not a.overlaps(b), [t.get_text() for t in axis.get_ticklabels()]


def test_the_joints_figure_has_a_panel_per_joint_and_the_length_on_one_residual_axis():
    fig = _joints()
    axes = fig.axes
    labels = [ax.get_xlabel() for ax in axes]
    assert labels == [f"q{j} (°)" for j in range(1, 7)] + ["L (mm)", "rows"]
    assert all(axes[0].get_shared_y_axes().joined(axes[0], ax) for ax in axes)
    assert {ax.get_subplotspec().get_geometry()[:2] for ax in axes} == {(2, 4)}
    assert all(ax.get_ylabel() == "residual ΔL (mm)" for ax in axes if ax.get_subplotspec().is_first_col())
    panel_texts = [t.get_text() for t in axes[5].texts]
    assert any(t.startswith("ρ = +") for t in panel_texts)  # the planted structure against q6
    assert axes[5].texts[0].get_fontweight() == "bold" and axes[0].texts[0].get_fontweight() == "normal"


def test_a_robot_of_other_joints_gets_a_panel_each():
    residuals, angles, lengths, _ = _data(joints=4)
    fig = figure_residual_joints(residuals, angles, lengths, "four joints")
    assert [ax.get_xlabel() for ax in fig.axes] == ["q1 (°)", "q2 (°)", "q3 (°)", "q4 (°)", "L (mm)", "rows"]
    width, height = _pixels(fig)
    assert 1.0 <= width / height <= 2.0


def test_sessions_are_runs_of_rows_and_bins_hold_equal_counts():
    assert session_runs(("a", "a", "b", "a"), 4) == [(0, 2, "a"), (2, 3, "b"), (3, 4, "a")]
    assert session_runs((), 3) == [(0, 3, "all")]
    x = np.arange(100.0)
    centres, medians = binned_medians(x, 2 * x, bins=4)
    assert centres.tolist() == pytest.approx([12.0, 37.0, 62.0, 86.5], abs=0.6)
    assert medians == pytest.approx(2 * centres)
    assert binned_medians(np.repeat([1.0, 2.0], 5), np.zeros(10))[0].size == 0


def _files(folder: Path) -> dict[str, tuple[bytes, int]]:
    return {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(folder.glob("diagnose-*.*"))}


def test_a_figure_is_written_again_only_when_its_content_changes(tmp_path):
    save(_order(), tmp_path / "diagnose-order")
    first = _files(tmp_path)
    assert stamp_of(tmp_path / "diagnose-order.png") is not None
    save(_order(), tmp_path / "diagnose-order")
    assert _files(tmp_path) == first  # the same bytes, and neither file touched
    png = tmp_path / "diagnose-order.png"
    other_raster = bytearray(png.read_bytes())  # another rasteriser's pixels with the same content stamp: kept
    other_raster[-20] ^= 0xFF
    png.write_bytes(bytes(other_raster))
    save(_order(), tmp_path / "diagnose-order")
    assert png.read_bytes() == bytes(other_raster)
    residuals, _, _, sessions = _data(seed=1)
    save(figure_residual_order(residuals, sessions, "other data"), tmp_path / "diagnose-order")
    assert all(_files(tmp_path)[name][0] != first[name][0] for name in first)


def test_the_stamp_is_a_png_text_chunk_after_the_header():
    png = b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + struct.pack(">II", 3, 2) + b"\0" * 5 + b"crc!"
    chunks = png_chunks(stamped(png + struct.pack(">I", 0) + b"IEND" + b"crc!", "abc 3x2"))
    assert [kind for kind, _ in chunks] == [b"IHDR", b"tEXt", b"IEND"]
    assert chunks[1][1] == b"calbench:content\0abc 3x2"


@pytest.mark.parametrize("name", DIAGNOSED)
def test_the_committed_diagnose_figures_are_readable_at_report_size(name):
    for stem in ("diagnose-joints", "diagnose-order"):
        header = dict(png_chunks((REFERENCE / name / f"{stem}.png").read_bytes()))[b"IHDR"]
        width, height = struct.unpack(">II", header[:8])
        assert width <= 2400 and 1.0 <= width / height <= 2.0, (stem, width, height)
        assert stamp_of(REFERENCE / name / f"{stem}.png") is not None


def test_the_committed_diagnose_figures_drawn_again_are_left_as_they_are(tmp_path, robotcali_old):
    """``python -m bench.tasks.diagnose_figures`` on a copy of the committed RobotCali.xlsx diagnosis (the fit of the
    paper's model again, seconds): no file rewritten, so ``git status`` stays clean."""
    committed = REFERENCE / "diagnose-robotcali-130"
    shutil.copytree(committed, tmp_path / "folder")
    before = _files(tmp_path / "folder")
    rebuild(tmp_path / "folder")
    assert _files(tmp_path / "folder") == before
    assert {name: data for name, (data, _) in before.items()} == {
        name: data for name, (data, _) in _files(committed).items()}
