"""``calbench calibrate``: fit one method on a robot's data and write the calibrated kinematics."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

from bench.cli.device_flags import add_device_argument, checked_device
from bench.cli.flag_values import add_loss_arguments, add_regularize_argument
from bench.cli.options import (
    add_data_source,
    add_limit_arguments,
    add_model_argument,
    add_selection_arguments,
    add_stop_arguments,
    cell_limits,
    check_threads,
    load_data,
    parameter_selection,
    stop_rule,
)
from bench.cli.robot_flags import hayati_hint


def cmd_calibrate(args: argparse.Namespace) -> int:

    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    import torch

    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.storage.run_folder import RunFolder
    from bench.tasks.calibrate import calibrate
    from optimizers.regularize import Tikhonov
    from optimizers.robust import RobustLoss

    check_threads(args)
    validation = _validation(args)
    regularize = Tikhonov(args.regularize)
    device = checked_device(args.device)
    _check_target(args.out, args.force or args.force_foreign, args.force_foreign)
    torch.set_num_threads(args.threads)
    dataset = load_data(args)
    result = calibrate(dataset, args.method, stop_rule(args), seed=args.seed, limits=cell_limits(args),
                       params=parameter_selection(args), model=args.model, box_scale=args.box_scale,
                       robust=RobustLoss(args.loss, args.loss_scale), validation=validation, regularize=regularize,
                       device=device)
    folder = RunFolder(args.out)
    folder.lock()
    try:  # every file into the staging folder, then one swap: a kill leaves the old calibration or the new one
        shutil.rmtree(folder.staging, ignore_errors=True)
        folder.staging.mkdir(parents=True)
        written = _write_calibration(args, dataset, result, folder.staging)
        folder.swap_in()
    except BaseException:  # a full disk, an interrupt: half a calibration is worth nothing, and would refuse the next
        shutil.rmtree(folder.staging, ignore_errors=True)
        raise
    finally:
        folder.close()
    summary = result.summary()
    print(f"{args.method} on {dataset.name}: {summary['evaluated_on']} RMSE {summary['before']['rmse']:.3f} -> "
          f"{summary['after']['rmse']:.3f} mm, MAX {summary['before']['max']:.3f} -> {summary['after']['max']:.3f} mm "
          f"({summary['iterations']} iterations, {summary['status']}; {summary['holdout_protocol']})")
    if result.regularization is not None:
        print(result.regularization.words(result.evaluated_on()))
    print(f"{'calibrated' if result.improved else 'fitted (not an improvement)'} robot: "
          f"{' and '.join(str(args.out / name) for name in written)} (use with --robot); "
          f"ROS kinematics calibration: {args.out / KINEMATICS_FILE}; "
          f"details: {args.out / 'calibration.json'}, correlations: {args.out / 'correlation.png'}")
    for caution in result.cautions():
        print(f"warning: {caution}", file=sys.stderr)
    for finding in result.findings:
        print(f"warning: {finding.text}", file=sys.stderr)
    if (hint := hayati_hint(dataset.robot)) is not None:
        print(f"warning: {hint}", file=sys.stderr)
    if result.findings:
        print("warning: see 'calbench identify' for the full analysis; '--params base' estimates the "
              "identifiable set only", file=sys.stderr)
    return 0


def _validation(args: argparse.Namespace):
    """``--validation`` (default :data:`bench.tasks.validation.DEFAULT_VALIDATION`), or ``--holdout F``, its older
    spelling of ``--validation holdout:F``; both at once are refused."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.tasks.validation import DEFAULT_VALIDATION, HOLDOUT, Validation, parse_validation

    if args.holdout is not None and args.validation is not None:
        raise ValueError("give --validation or --holdout (the same as --validation holdout:F), not both")
    if args.holdout is not None:
        return Validation(HOLDOUT, share=args.holdout, flag="--holdout")
    return parse_validation(args.validation or DEFAULT_VALIDATION)


def _check_target(out: Path, force: bool, force_foreign: bool = False) -> None:
    """Refuses an ``--out`` that is a file or a filesystem root, that holds a calibration without ``--force``, or
    that holds other files (the swap would replace them), a calibration or a staging folder (``.NAME.partial``,
    discarded) with files calbench did not write without ``--force-foreign``, a staging folder that is a symbolic
    link, and an ``--out`` whose parent cannot be written."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.storage.foreign import refuse_foreign
    from bench.storage.locks import refuse_link
    from bench.storage.run_folder import RunFolder, RunFolderError

    staging = RunFolder(out).staging  # (refuses a filesystem root)
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"--out {out} is a file, not a folder")
    refuse_link(staging)
    if out.is_dir() and any(out.iterdir()):
        if not (out / CALIBRATION_FILE).is_file():
            raise RunFolderError(f"--out {out} holds other files; give a new or empty folder for the calibration")
        if not force:
            raise RunFolderError(f"--out {out} holds a calibration already; give --force to replace it")
        refuse_foreign(out, f"--out {out}", force_foreign, CALIBRATION_FILES.__contains__)
    refuse_foreign(staging, f"the staging folder {staging}", force_foreign, CALIBRATION_FILES.__contains__)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise RunFolderError(f"cannot create --out {out}: {err.strerror or err}") from None
    if not os.access(out.parent, os.W_OK):
        raise RunFolderError(f"--out {out}: its folder {out.parent} is not writable")


def _write_calibration(args: argparse.Namespace, dataset, result, folder: Path) -> list[str]:
    """calibrated.toml (a DH table only; ``--robot`` of calbench), calibrated.urdf (the robot description),
    calibrated-kinematics.yaml (its chain's joint origins as a ROS driver's kinematics calibration,
    :mod:`kinematics.ros_yaml`), calibration.json and the correlation figure into ``folder``; returns the names of
    the robot files."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.reporting.figures import figure_correlation, save
    from bench.storage.run_folder import write_atomically
    from kinematics import DHTable
    from kinematics.loaders import urdf_source
    from kinematics.robot import robot_toml
    from kinematics.ros_yaml import kinematics_yaml
    from kinematics.urdf import calibrated_copy, write_urdf

    summary = result.summary()
    written = ["calibrated.urdf"]
    if isinstance(result.robot, DHTable):  # a chain (MDH, Hayati, URDF) has no DH table: its URDF says it all
        anchor = ", ".join(f"{v:.6f}" for v in result.anchor)
        comment = (f"{args.method} on {dataset.name} ({summary['train_rows']} rows); "
                   f"cable-encoder port P_E = ({anchor}) mm")
        if args.model != "cable":
            extra = [n for n in result.layout.names[result.layout.n_base:]]
            comment += (f"\nmeasurement model {args.model}: its {len(extra)} further parameters ({', '.join(extra[:6])}"
                        f"{', ...' if len(extra) > 6 else ''}) are in calibration.json")
        write_atomically(folder / "calibrated.toml", robot_toml(result.robot, comment).encode())
        written.insert(0, "calibrated.toml")
    source = urdf_source(args.robot)
    if source is not None and getattr(result.robot, "parameterisation", None) == "urdf":  # the user's file, its
        text = calibrated_copy(source, result.robot, args.base_link, args.tool_link)  # origins calibrated
        write_atomically(folder / "calibrated.urdf", text.encode("utf-8"))
        base, tool = args.base_link, args.tool_link
    else:
        temp = write_urdf(result.robot, folder / ".calibrated.urdf.tmp", tool_link="flange")
        os.replace(temp, folder / "calibrated.urdf")
        base, tool = "base_link", "flange"
    yaml = kinematics_yaml(folder / "calibrated.urdf", base, tool,
                           comment=f"Written by calbench calibrate: {args.method} on {dataset.name}.")
    write_atomically(folder / KINEMATICS_FILE, yaml.encode("utf-8"))
    write_atomically(folder / CALIBRATION_FILE, (json.dumps(summary, indent=2) + "\n").encode())
    save(figure_correlation(result.identifiability, f"Correlation of the estimates, {args.method} on {dataset.name}"),
         folder / "correlation")
    return written


CALIBRATION_FILE = "calibration.json"
KINEMATICS_FILE = "calibrated-kinematics.yaml"
CALIBRATION_FILES = frozenset({"calibrated.toml", "calibrated.urdf", KINEMATICS_FILE, CALIBRATION_FILE,
                               "correlation.png", "correlation.svg"})  # what _write_calibration writes


def add_parsers(sub) -> None:
    """The subcommand parsers of this module on ``sub`` (``build_parser``'s subparsers)."""
    calibrate = sub.add_parser("calibrate", help="calibrate one robot: fit a method, write the calibrated DH table",
                               description="Fit one method on a data set (a seeded share held out to check it, or "
                                           "k-fold cross-validation: --validation) and "
                                           "write calibrated.toml (the DH table, readable by --robot), calibrated.urdf "
                                           "(the same chain as a URDF), calibrated-kinematics.yaml (each joint's "
                                           "origin as x y z roll pitch yaw, a ROS driver's kinematics calibration) "
                                           "and calibration.json (parameters, anchor, metrics).")
    add_data_source(calibrate)
    calibrate.add_argument("--method", default="ukf-vslm", help="a method name or spec (default: ukf-vslm)")
    calibrate.add_argument("--validation", default=None, metavar="holdout:F|kfold:K|loo",
                           help="how the result is checked on rows its fit did not see: holdout:F holds out a seeded "
                                "share F of the rows and fits the rest (0 fits every row); kfold:K fits K times, each "
                                "on K-1 of K seeded folds of random rows, and reports the pooled held-out RMSE, its "
                                "standard error over the folds and the nominal's on the same folds, while the written "
                                "parameters are the fit on all rows; loo is K = the rows (at most 200). For a few "
                                "dozen poses kfold:5 says more than a hold-out of a handful (default: holdout:0.2)")
    calibrate.add_argument("--holdout", type=float, default=None, metavar="F",
                           help="the same as --validation holdout:F (the older spelling, still accepted)")
    calibrate.add_argument("--seed", type=int, default=0,
                           help="seed of the hold-out draw or the folds, and of the method (default: 0)")
    calibrate.add_argument("--box-scale", type=float, default=1.0,
                           help="scale the default box (±5 mm, ±8°, the port ±5 mm, a tracker's frame and tool "
                                "±200 mm, ±180°) by this factor; where the fit ends "
                                "on the box (calibration.json's warnings say so), a wider box lets the data decide "
                                "(default: 1)")
    add_loss_arguments(calibrate)
    add_device_argument(calibrate)
    add_regularize_argument(calibrate)
    add_stop_arguments(calibrate, default="relative")
    add_model_argument(calibrate)
    add_selection_arguments(calibrate)
    calibrate.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default: 1)")
    add_limit_arguments(calibrate, "the fit may take", "the fit may allocate")
    calibrate.add_argument("--out", type=Path, default=Path("results") / "calibration",
                           help="output folder (default: results/calibration)")
    calibrate.add_argument("--force", action="store_true",
                           help="replace the calibration --out holds (default: refuse; the new one is written beside "
                                "it and swapped in whole, so a kill leaves either)")
    calibrate.add_argument("--force-foreign", action="store_true",
                           help="--force, and remove as well the files in --out that calbench did not write (--force "
                                "alone refuses and names them)")
    calibrate.set_defaults(handler=cmd_calibrate)
