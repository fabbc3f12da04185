"""The ``piezolin`` command line."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path


def _demo(args: argparse.Namespace) -> int:
    from piezolin import demo

    report = demo.run_offline(
        out_dir=Path(args.out), frequency_hz=args.frequency, rate_hz=args.rate, periods=args.periods
    )
    print(demo.format_report(report))
    return 0


def _identify(args: argparse.Namespace) -> int:
    from piezolin.identification import identify, load_record, plot_fit

    u, y = load_record(args.record)
    n: float | str | None = "free" if args.free_n else args.n
    fit = identify(u, y, n=n)  # type: ignore[arg-type]
    fit.save(args.out)
    print(fit.report())
    print(f"parameters written to {args.out}")
    if args.plot:
        print(f"loop plot written to {plot_fit(args.plot, u, y, fit)}")
    return 0 if fit.invertible else 3


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="piezolin", description="Open-loop Bouc-Wen hysteresis compensation for piezo actuators."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    d = sub.add_parser(
        "demo",
        help="the paper's experiment: 80 µm sine, uncompensated vs compensated, with loop plots",
    )
    d.add_argument("--out", default="demo-out", help="directory for report and figures (default: demo-out)")
    d.add_argument("--frequency", type=float, default=0.1, help="reference frequency in Hz (default: 0.1)")
    d.add_argument("--rate", type=float, default=1000.0, help="sample rate in Hz (default: 1000)")
    d.add_argument("--periods", type=int, default=3, help="periods to run; metrics use the last (default: 3)")
    d.set_defaults(func=_demo)

    i = sub.add_parser("identify", help="fit the Bouc-Wen model to a measured (u, y) record")
    i.add_argument("record", help="CSV with columns u_v and y_um (others ignored), or .npz with those arrays")
    i.add_argument("--out", required=True, help="TOML parameter file to write (read by `piezolin run`)")
    i.add_argument("--plot", help="PNG of measured and model loops")
    g = i.add_mutually_exclusive_group()
    g.add_argument("--n", type=float, default=None, help="hold the exponent n at this value (default 1)")
    g.add_argument("--free-n", action="store_true", help="estimate the exponent n too")
    i.set_defaults(func=_identify)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (ValueError, RuntimeError, OSError) as e:  # ParameterError, InputError, IdentificationError
        print(f"piezolin {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
