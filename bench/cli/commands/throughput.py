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

    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    import pandas as pd

    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.performance.throughput import check_memory, measure_throughput, parameterisation_table, scaling_table
    from bench.reporting.tables import markdown_table

    check_memory(args.batch, args.poses)
    kernel = "compiled" if args.compiled else args.kernel
    headline = measure_throughput(200, 96, kernel=kernel, threads=args.threads[0])
    by_kind = [measure_throughput(200, 96, kernel=kernel, threads=args.threads[0], parameterisation=kind,
                                  ceiling=False) for kind in args.parameterisation]
    rows = scaling_table(args.batch, args.poses, args.threads, kernel)
    frame = pd.DataFrame(rows)
    shown = frame.assign(residual_ms=frame.residual_ms.map("{:.3f}".format),
                         poses_per_second=frame.poses_per_second.map(lambda v: f"{v / 1e6:.1f} M"),
                         ceiling_poses_per_second=frame.ceiling_poses_per_second.map(lambda v: f"{v / 1e6:.1f} M"),
                         fraction_of_ceiling=frame.fraction_of_ceiling.map(lambda v: f"{100 * v:.1f} %"),
                         first_call_seconds=frame.first_call_seconds.map("{:.3f}".format),
                         peak_rss_mib=frame.peak_rss_mib.map("{:.0f}".format))
    text = (f"Cable residuals, {headline['kernel']}, B = 200 x N = 96, {headline['threads']} thread(s): "
            f"{headline['poses_per_second'] / 1e6:.1f} M pose evaluations/s (median; best round "
            f"{headline['poses_per_second_best'] / 1e6:.1f} M/s); the C reference of the same formulation "
            f"({headline['ceiling_note']}): {headline['ceiling_poses_per_second'] / 1e6:.1f} M/s, so the kernel "
            f"runs at {100 * headline['fraction_of_ceiling']:.1f} % of that ceiling (results agree to "
            f"{headline['ceiling_max_difference_mm']:.1e} mm). Jacobian B = 1, N = 96: closed form "
            f"{1e3 * headline['jacobian_analytic_seconds']:.3f} ms, torch.func "
            f"{1e3 * headline['jacobian_autodiff_seconds']:.3f} ms ({headline['jacobian_speedup']:.0f}x).\n\n"
            f"Per parameterisation (the IRB 120; B = 200 x N = 96 residuals, {headline['kernel']} for dh, eager chains "
            f"otherwise; Jacobian B = 1, N = 96):\n\n{markdown_table(parameterisation_table(by_kind))}\n\n"
            f"Scaling (median residual time per call; the C ceiling is one thread; peak RSS of the process so "
            f"far):\n\n"
            f"{markdown_table(shown)}\n")
    print(text)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "throughput.md").write_text(text)
        (args.out / "throughput.json").write_text(json.dumps({"headline": headline, "parameterisations": by_kind,
                                                              "scaling": rows}, indent=2) + "\n")
        print(f"written: {args.out / 'throughput.md'}, {args.out / 'throughput.json'}")
    return 0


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
                                 "choice, compiled for large batches), 'eager' (eager torch) or 'compiled' "
                                 "(torch.compile)")
    throughput.add_argument("--compiled", action="store_true", help="the same as --kernel compiled")
    throughput.add_argument("--parameterisation", type=parameterisation_list, default=["dh", "mdh", "hayati", "urdf"],
                            help="kinematic parameterisations timed side by side, comma list (default: "
                                 "dh,mdh,hayati,urdf; urdf: the joint origins of the IRB 120's URDF)")
    throughput.add_argument("--out", type=Path, default=None, help="also write throughput.md and throughput.json here")
    throughput.set_defaults(handler=cmd_throughput)
