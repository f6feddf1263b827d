"""``calbench throughput``: the kernel's throughput against the C ceiling."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bench.cli.options import (
    int_list,
    parameterisation_list,
)


def cmd_throughput(args: argparse.Namespace) -> int:
    """Times the headline (B = 200 x N = 96, with the Jacobians and the C ceiling), each ``--parameterisation`` and the
    ``--batch`` x ``--poses`` x ``--threads`` grid; prints them with each time's spread (the relative IQR of
    :mod:`bench.performance.throughput`) and, with ``--out``, writes ``throughput.md`` and ``throughput.json``
    (every figure, spreads included: ``*_relative_iqr``)."""

    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.performance.throughput import check_memory, measure_throughput, parameterisation_table, scaling_table
    from bench.reporting.tables import markdown_table

    check_memory(args.batch, args.poses)
    kernel = "compiled" if args.compiled else args.kernel
    headline = measure_throughput(200, 96, kernel=kernel, threads=args.threads[0])
    by_kind = [measure_throughput(200, 96, kernel=kernel, threads=args.threads[0], parameterisation=kind,
                                  ceiling=False) for kind in args.parameterisation]
    rows = scaling_table(args.batch, args.poses, args.threads, kernel)
    text = (f"{headline_text(headline)}\n\n"
            f"Per parameterisation (the IRB 120; B = 200 x N = 96 residuals, {headline['kernel']} for dh, eager chains "
            f"otherwise; Jacobian B = 1, N = 96; median time per call and its IQR relative to it):\n\n"
            f"{markdown_table(parameterisation_table(by_kind))}\n\n"
            f"Scaling (median residual time per call; *_iqr: the interquartile range of the per-call time over the "
            f"timed blocks, relative to the median, for of ceiling the kernel's and the ceiling's combined; the C "
            f"ceiling is one thread, so a kernel on more threads can pass 100 %; peak RSS of the process so "
            f"far):\n\n"
            f"{markdown_table(scaling_shown(rows))}\n")
    print(text)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "throughput.md").write_text(text)
        (args.out / "throughput.json").write_text(json.dumps({"headline": headline, "parameterisations": by_kind,
                                                              "scaling": rows}, indent=2) + "\n")
        print(f"written: {args.out / 'throughput.md'}, {args.out / 'throughput.json'}")
    return 0


def headline_text(h: dict) -> str:
    """The headline paragraph of ``calbench throughput`` from :func:`~bench.performance.throughput.measure_throughput`'s
    result ``h`` (with the Jacobians), each speed with its relative IQR."""
    return (f"Cable residuals, {h['kernel']}, B = 200 x N = 96, {h['threads']} thread(s): "
            f"{h['poses_per_second'] / 1e6:.1f} M pose evaluations/s (median of {h['residual_blocks']} timed blocks, "
            f"IQR {100 * h['residual_relative_iqr']:.1f} % of it; best block {h['poses_per_second_best'] / 1e6:.1f} "
            f"M/s); the C reference of the same formulation ({h['ceiling_note']}): "
            f"{h['ceiling_poses_per_second'] / 1e6:.1f} M/s (IQR {100 * h['ceiling_relative_iqr']:.1f} %), so the "
            f"kernel runs at {100 * h['fraction_of_ceiling']:.1f} % of that ceiling (the ratio of the medians, IQR "
            f"{100 * h['fraction_of_ceiling_relative_iqr']:.1f} % of it; results agree to "
            f"{h['ceiling_max_difference_mm']:.1e} mm). Jacobian B = 1, N = 96: closed form "
            f"{1e3 * h['jacobian_analytic_seconds']:.3f} ms (IQR {100 * h['jacobian_analytic_relative_iqr']:.1f} %), "
            f"torch.func {1e3 * h['jacobian_autodiff_seconds']:.3f} ms "
            f"(IQR {100 * h['jacobian_autodiff_relative_iqr']:.1f} %; {h['jacobian_speedup']:.0f}x).")


def scaling_shown(rows: list[dict]):
    """:func:`~bench.performance.throughput.scaling_table`'s ``rows`` formatted for the printed table (a
    ``pandas.DataFrame``; the spreads as percentages of their figure)."""
    # deferred: the parser and --help load none of the bench (no pandas); a command loads what it runs
    import pandas as pd

    frame = pd.DataFrame(rows)
    def percent(value: float) -> str:
        return f"{100 * value:.1f} %"

    return frame.assign(residual_ms=frame.residual_ms.map("{:.3f}".format),
                        residual_relative_iqr=frame.residual_relative_iqr.map(percent),
                        poses_per_second=frame.poses_per_second.map(lambda v: f"{v / 1e6:.1f} M"),
                        ceiling_poses_per_second=frame.ceiling_poses_per_second.map(lambda v: f"{v / 1e6:.1f} M"),
                        ceiling_relative_iqr=frame.ceiling_relative_iqr.map(percent),
                        fraction_of_ceiling=frame.fraction_of_ceiling.map(lambda v: f"{100 * v:.1f} %"),
                        fraction_of_ceiling_relative_iqr=frame.fraction_of_ceiling_relative_iqr.map(percent),
                        first_call_seconds=frame.first_call_seconds.map("{:.3f}".format),
                        peak_rss_mib=frame.peak_rss_mib.map("{:.0f}".format)).rename(columns={
                            "residual_relative_iqr": "residual_iqr", "ceiling_relative_iqr": "ceiling_iqr",
                            "fraction_of_ceiling_relative_iqr": "of_ceiling_iqr"})


def add_parsers(sub) -> None:
    """The subcommand parsers of this module on ``sub`` (``build_parser``'s subparsers)."""
    throughput = sub.add_parser("throughput", help="FK/Jacobian throughput and how time grows with poses and swarm",
                                description="Time the cable-residual kernel (B parameter sets x N poses) and the "
                                            "Jacobian on synthetic IRB 120 poses; print a scaling table.")
    throughput.add_argument("--batch", type=int_list, default=[1, 10, 100, 200, 1000],
                            help="parameter sets per call (swarm sizes), comma list (default: 1,10,100,200,1000)")
    throughput.add_argument("--poses", type=int_list, default=[96, 1042],
                            help="poses per call, comma list (default: 96,1042)")
    throughput.add_argument("--threads", type=int_list, default=[1, 2],
                            help="torch threads, comma list (default: 1,2)")
    # bench.performance.throughput.KERNELS (tests/test_fk_speed.py checks they agree)
    kernels = ("default", "eager", "compiled")
    throughput.add_argument("--kernel", choices=kernels, default="default",
                            help="the cable kernel path: 'default' (what calbench table runs: CALBENCH_COMPILE's "
                                 "choice, compiled ahead of time unless it says 0), 'eager' (eager torch) or "
                                 "'compiled' (compiled ahead of time whatever it says)")
    throughput.add_argument("--compiled", action="store_true", help="the same as --kernel compiled")
    throughput.add_argument("--parameterisation", type=parameterisation_list, default=["dh", "mdh", "hayati", "urdf"],
                            help="kinematic parameterisations timed side by side, comma list (default: "
                                 "dh,mdh,hayati,urdf; urdf: the joint origins of the IRB 120's URDF)")
    throughput.add_argument("--out", type=Path, default=None, help="also write throughput.md and throughput.json here")
    throughput.set_defaults(handler=cmd_throughput)
