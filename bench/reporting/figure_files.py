"""A figure's files, PNG and SVG (:func:`save`), rewritten only when its content changes, so that drawing a committed
folder's figures again (``calbench report``, :mod:`bench.tasks.diagnose_figures`) leaves ``git status`` clean.

The content is the SVG (vector paths and glyphs, element ids from a fixed salt, no date: the same bytes for the same
figure in any process) and the PNG's pixel size. Its SHA-256, the *stamp*, rides in the PNG as a ``tEXt`` chunk
(:data:`STAMP_KEY`). A PNG whose stamp is the new figure's is left as it is, even where another rasteriser (a
FreeType or zlib of another build) would give other bytes for the same figure; the SVG is compared byte for byte.
"""

from __future__ import annotations

import hashlib
import io
import struct
import zlib
from pathlib import Path

import matplotlib
from matplotlib.figure import Figure

from bench.storage.run_folder import write_atomically

DPI = 150
STAMP_KEY = b"calbench:content"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_chunks(png: bytes) -> list[tuple[bytes, bytes]]:
    """``(type, data)`` of each chunk of ``png``, in order; ``[]`` for bytes that are not a PNG."""
    if not png.startswith(PNG_SIGNATURE):
        return []
    chunks, at = [], len(PNG_SIGNATURE)
    while at + 8 <= len(png):
        length, kind = struct.unpack(">I4s", png[at:at + 8])
        chunks.append((kind, png[at + 8:at + 8 + length]))
        at += 12 + length
    return chunks


def content_stamp(png: bytes, svg: bytes) -> str:
    """The stamp of a figure drawn as ``png`` and ``svg`` (module docstring): the SVG's SHA-256 and the PNG's size."""
    header = dict(png_chunks(png)).get(b"IHDR", b"\0" * 8)
    width, height = struct.unpack(">II", header[:8])
    return f"{hashlib.sha256(svg).hexdigest()} {width}x{height}"


def stamp_of(path: Path) -> str | None:
    """The stamp that the PNG ``path`` carries; ``None`` for a missing file or one without a stamp."""
    if not path.is_file():
        return None
    for kind, data in png_chunks(path.read_bytes()):
        key, _, value = data.partition(b"\0")
        if kind == b"tEXt" and key == STAMP_KEY:
            return value.decode("latin-1")
    return None


def stamped(png: bytes, stamp: str) -> bytes:
    """``png`` with a ``tEXt`` chunk ``STAMP_KEY: stamp`` after its header (where readers that stop at the image
    data, as Pillow's ``Image.info`` does, still see it)."""
    data = STAMP_KEY + b"\0" + stamp.encode("latin-1")
    chunk = struct.pack(">I", len(data)) + b"tEXt" + data + struct.pack(">I", zlib.crc32(b"tEXt" + data))
    after_header = len(PNG_SIGNATURE) + 12 + 13  # IHDR: length, type, 13 bytes of data, CRC
    return png[:after_header] + chunk + png[after_header:]


def write_figure_files(png_path: Path, png: bytes, svg_path: Path, svg: bytes) -> list[Path]:
    """Writes the figure's ``png`` (stamped) and ``svg`` where they differ from what the paths hold (module
    docstring); returns the paths written, ``[]`` when the figure is unchanged."""
    stamp = content_stamp(png, svg)
    written = []
    if stamp_of(png_path) != stamp:
        write_atomically(png_path, stamped(png, stamp), durable=False)
        written.append(png_path)
    if not svg_path.is_file() or svg_path.read_bytes() != svg:
        write_atomically(svg_path, svg, durable=False)
        written.append(svg_path)
    return written


def save(fig: Figure, stem: Path) -> list[Path]:
    """Writes ``stem.png`` and ``stem.svg`` (the SVG's element ids from a fixed salt, so the same figure gives the
    same bytes in any process), each only where its content changed (module docstring: a folder whose figures are
    drawn again stays as it was); returns both paths."""
    png, svg = stem.with_suffix(".png"), stem.with_suffix(".svg")
    raster, vector = io.BytesIO(), io.BytesIO()
    fig.savefig(raster, format="png", dpi=DPI)
    fig.set_layout_engine("none")  # the SVG keeps the PNG's layout rather than computing it again
    with matplotlib.rc_context({"svg.hashsalt": "calbench"}):
        fig.savefig(vector, format="svg", metadata={"Date": None})
    write_figure_files(png, raster.getvalue(), svg, vector.getvalue())
    return [png, svg]
