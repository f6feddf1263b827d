"""The parsing of the data flags that take a small language of their own: ``--columns`` and ``--tool`` (here, so
that ``--help`` and :mod:`bench.cli.options` stay free of torch and short)."""

from __future__ import annotations

import math
from pathlib import Path


def column_map(given: str) -> tuple[tuple[str, str], ...]:
    """``--columns``: ``"a=q1,b=L"``, or the path of a TOML file whose ``[columns]`` table maps ``a = "q1"``, as
    ``(file name, format name)`` pairs; a usage error names what is wrong."""
    if not given.strip():
        return ()
    if given.strip().endswith(".toml"):
        # deferred: tomllib only for a mapping file
        import tomllib

        path = Path(given.strip())
        try:
            table = tomllib.loads(path.read_text()).get("columns")
        except (OSError, tomllib.TOMLDecodeError) as err:
            raise ValueError(f"--columns {path}: cannot read it ({err})") from None
        if not isinstance(table, dict) or not all(isinstance(v, str) for v in table.values()):
            raise ValueError(f"--columns {path}: needs a [columns] table of file name = \"format name\" pairs")
        return tuple((str(k), v) for k, v in table.items())
    pairs = [item.strip() for item in given.split(",") if item.strip()]
    bad = [item for item in pairs if item.count("=") != 1 or not all(part.strip() for part in item.split("="))]
    if bad:
        raise ValueError(f"--columns takes file=format pairs separated by commas, got {', '.join(map(repr, bad))}")
    return tuple((item.split("=")[0].strip(), item.split("=")[1].strip()) for item in pairs)


Point = tuple[float, float, float]


def three_numbers(text: str, flag: str, form: str = "x,y,z in mm") -> tuple[float, float, float]:
    """``x,y,z``: three finite numbers, else a usage error that names ``flag`` and what it takes (``form``)."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{flag} takes {form} (three finite numbers; write {flag}=-1,2,3 for a negative first one), "
                         f"got {text!r}")
    return values[0], values[1], values[2]


def tool_point(given: str | None) -> Point | tuple[Point, ...] | None:
    """``--tool x,y,z`` (mm): three finite numbers; ``x,y,z;x,y,z;...``: one point per reflector of a tracker file
    with several (:mod:`kinematics.reflectors`), as a tuple of points; else a usage error; ``None`` when not
    given."""
    if given is None:
        return None
    form = "x,y,z in mm, or one x,y,z per reflector separated by ';'"
    points = [three_numbers(part, "--tool", form) for part in given.split(";")]
    return points[0] if len(points) == 1 else tuple(points)


def add_loss_arguments(parser) -> None:
    """``--loss`` and ``--loss-scale`` (:mod:`optimizers.robust`; the protocol checks the values, so that ``--help``
    loads no torch)."""
    parser.add_argument("--loss", default="linear",
                        help="the fit's loss, scipy.optimize.least_squares's: linear (least squares, the paper's), "
                             "soft_l1, huber or cauchy; each method minimises the mean robust cost s^2*rho((r/s)^2) "
                             "instead of the mean squared residual (the validation RMSE and the truth metrics stay on "
                             "plain residuals) (default: linear)")
    parser.add_argument("--loss-scale", type=float, default=1.0,
                        help="the robust loss's scale s in mm (scipy's f_scale): residuals well inside it count as in "
                             "least squares, larger ones less; of the order of the inlier noise, e.g. 3 sigma "
                             "(default: 1)")


def add_regularize_argument(parser) -> None:
    """``--regularize λ`` (:mod:`optimizers.regularize`; :class:`optimizers.regularize.Tikhonov` checks the value, so
    that ``--help`` loads no torch)."""
    parser.add_argument("--regularize", type=float, default=0.0, metavar="LAMBDA",
                        help="Tikhonov regularisation toward the nominal: the fit minimises the sum of squared "
                             "residuals plus LAMBDA * sum(((x - nominal) / s)^2) over the robot's geometric parameters "
                             "(s = 1 mm for lengths, 1 mrad for angles; not the port, the tracker's frame, the tool "
                             "point or model extensions), for few or poorly exciting poses. LAMBDA = (noise in mm)^2 / "
                             "(prior spread in mm)^2, e.g. 0.0025 for 0.05 mm noise and 1 mm spread. The same fit "
                             "without it is reported beside it (held-out RMSE, distance from the nominal, condition "
                             "number) (default: 0, none)")
