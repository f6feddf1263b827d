"""``--parameterisation`` and ``--base-frame``: a user's DH table parameterised as the built-in scenarios are
(:func:`kinematics.chain.parameterise`), and the hint to use Hayati's where a table has parallel axes. Here, so that
``--help`` and :mod:`bench.cli.options` stay free of torch and short."""

from __future__ import annotations

import argparse

PARAMETERISATIONS = ("dh", "mdh", "hayati")


def add_parameterisation_arguments(parser: argparse.ArgumentParser) -> None:
    """The two flags, read by :func:`parameterised`."""
    parser.add_argument("--parameterisation", choices=PARAMETERISATIONS, default="dh",
                        help="how a DH table's deviations are parameterised: dh (standard, four per joint), mdh "
                             "(Craig's modified DH) or hayati (a tilt beta instead of d on links whose consecutive "
                             "axes are parallel, where standard DH is ill-conditioned) (default: dh)")
    parser.add_argument("--base-frame", action="store_true",
                        help="identify the robot's base frame too (base_x, base_y, base_z mm, base_rz, base_ry, "
                             "base_rx), e.g. an instrument's frame; --model position and pose always do")


def parameterised(robot, args: argparse.Namespace):
    """``robot`` (a DH table or a chain) in ``--parameterisation`` with the base group of ``--base-frame``; a
    :class:`ValueError` naming the flags for a chain (a URDF's joint origins are its parameters)."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from kinematics.chain import parameterise
    from kinematics.robot import DHTable

    kind, base = getattr(args, "parameterisation", "dh"), getattr(args, "base_frame", False)
    if kind == "dh" and not base:
        return robot
    if not isinstance(robot, DHTable):
        raise ValueError(f"--parameterisation and --base-frame apply to a DH table (--robot irb120, ur5 or a TOML "
                         f"file); robot {robot.name!r} is a chain, whose joint origins are its parameters")
    return parameterise(robot, kind, base=base)


def hayati_hint(robot) -> str | None:
    """A warning for a standard DH table with (near-)parallel consecutive axes, naming the joints, else ``None``."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from kinematics.chain import parallel_joints
    from kinematics.robot import DHTable

    if not isinstance(robot, DHTable):
        return None
    pairs = parallel_joints(robot)
    if not pairs:
        return None
    runs: list[list[int]] = []
    for first, second in pairs:
        if runs and runs[-1][-1] == first:
            runs[-1].append(second)
        else:
            runs.append([first, second])
    named = ", ".join(f"{run[0]} and {run[1]}" if len(run) == 2 else f"{run[0]}–{run[-1]}" for run in runs)
    return (f"robot {robot.name!r}: the axes of joints {named} are parallel; standard DH tilts such an axis only by "
            f"moving its common normal far along it (the d of those links is ill-conditioned: large σ, "
            f"correlations near ±1), so --parameterisation hayati identifies the tilt β instead")


def assumed_robot(args: argparse.Namespace, data: str, robot: str) -> tuple[str, ...]:
    """A note for a data file read without ``--robot`` (the default, the paper's IRB 120, is assumed), else none:
    data of another arm then fit a wrong nominal model, which calibrate would make look improved."""
    given = getattr(args, "argv", None) or []
    if getattr(args, "data", None) == "synthetic" or any(item == "--robot" or item.startswith("--robot=")
                                                         for item in given):
        return ()
    return (f"no --robot given: {data} is read as measured on the {robot}, the default (the paper's arm); give "
            f"--robot (a preset, a DH table TOML file or a URDF) if it was another",)
