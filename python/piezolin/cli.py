"""The ``piezolin`` command line."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path


def _demo(args: argparse.Namespace) -> int:
    from piezolin import demo, profiles

    out = Path(args.out)
    given = [f"--{k.replace('_', '-')}" for k in ("paper", "frequency", "periods", "ideal_plant", "profile")
             if (v := getattr(args, k)) is not None and v is not False]  # 0 is given: 0 == False
    if args.xy:
        if given:
            raise ValueError(f"{', '.join(given)}: not with --xy (its own actuator, two axes behind the piezolin "
                             "profile's amplifier)")
        result = demo.run_xy(out, demo.XY_QUICK if args.quick else demo.XY_FULL)
        print(demo.xy.format_summary(result))
    elif args.paper:
        if args.quick:
            raise ValueError("--quick: not with --paper (the paper's experiment has its own --periods)")
        freq = 0.1 if args.frequency is None else args.frequency
        result = demo.run_paper(out, frequency_hz=freq, ideal_plant=args.ideal_plant,
                                periods=3.0 if args.periods is None else args.periods,
                                profile=args.profile or profiles.DEFAULT)
        print(demo.paper.format_summary(result))
    else:
        only_paper = [k for k in given if k not in ("--paper", "--profile")]
        if only_paper:
            raise ValueError(f"{', '.join(only_paper)}: only with --paper (the paper's experiment)")
        result = demo.run_complete(out, demo.QUICK if args.quick else demo.FULL, profile=args.profile or profiles.DEFAULT)
        print(demo.complete.format_summary(result))
    print(f"report: {out / 'report.md'}")
    return 0


def _report(args: argparse.Namespace) -> int:
    from piezolin import report

    if args.frequency is not None and not (math.isfinite(args.frequency) and args.frequency > 0):
        raise ValueError(f"--frequency must be a finite number of Hz > 0, got {args.frequency}")
    window = None
    if args.window is not None:
        try:
            start, end = (float(v) for v in args.window.split(":"))
        except ValueError:
            raise ValueError(f"--window must be START:END in s, got {args.window!r}") from None
        window = (start, end)
    result = report.report(args.record, args.out, vs=args.vs, frequency_hz=args.frequency, window_s=window)
    print(json.dumps(result, indent=2))
    return 0


def _coupling(args: argparse.Namespace) -> int:
    from piezolin import coupling

    axes, k = coupling.from_records(args.records)
    path = coupling.write_file(args.out, axes, k, source=", ".join(args.records))
    shown = "; ".join(f"{a} ← " + ", ".join(f"{b} {k.percent()[i, j]:+.3f} %" for j, b in enumerate(axes) if j != i)
                      for i, a in enumerate(axes))
    print(f"piezolin coupling: {shown}\ncoupling written to {path} ([coupling] file = \"{path}\")")
    return 0


def _recover(args: argparse.Namespace) -> int:
    from piezolin import record

    path = record.recover(args.rows, args.out)
    print(f"piezolin recover: record written to {path}")
    return 0


def _identify(args: argparse.Namespace) -> int:
    from piezolin.identification import identify, load_record, plot_fit, recorded_sensor_offset_um

    u, y = load_record(args.record)
    n: float | str | None = "free" if args.free_n else args.n
    if (args.creep or args.dynamics) and args.fs is None:
        raise ValueError("--creep and --dynamics need the record's sample rate --fs HZ")
    fit = identify(u, y, n=n, fs=args.fs, creep=args.creep, dynamics=args.dynamics)  # type: ignore[arg-type]
    fit.save(args.out, recorded_offset_um=recorded_sensor_offset_um(args.record))
    print(fit.report())
    print(f"parameters written to {args.out}")
    if args.plot:
        print(f"loop plot written to {plot_fit(args.plot, u, y, fit, fs=args.fs)}")
    return 0 if fit.usable else 3


def _calibrate(args: argparse.Namespace) -> int:
    from piezolin.calibration import calibrate, duration_s
    from piezolin.demo.runs import Progress

    progress = Progress("calibration", duration_s(args.hold_s))
    if not 0 <= args.creep_tail_s <= 1e6:
        raise ValueError(f"--creep-tail-s must be in [0, 1e6] s (0: no extrapolation), got {args.creep_tail_s}")
    result = calibrate(args.config, args.out, hold_s=args.hold_s, amplitude_v=args.amplitude_v, plot=args.plot,
                       progress=progress, creep_tail_s=args.creep_tail_s or None, model=args.model,
                       dead_time=args.dead_time, axis=args.axis)
    progress.done_text("recorded")
    print(result.report())
    print(f"model written to {args.out} (record: {result.record_path})")
    return 0 if result.fit.usable else 3


def _parse_bending(text: str) -> tuple[float, float]:
    try:
        f, z = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected FREQ_HZ:DAMPING, e.g. 800:0.02, got {text!r}") from None
    return f, z


def _parse_injection(text: str) -> tuple[float, bytes]:
    at, sep, line = text.partition(":")
    try:
        if not sep:
            raise ValueError
        # Backslash escapes (\xff, \n) give bytes the shell cannot pass as they are.
        return float(at), line.encode("latin-1").decode("unicode_escape").encode("latin-1")
    except (ValueError, UnicodeError):
        raise argparse.ArgumentTypeError(f"expected SECONDS:TEXT, got {text!r}") from None


def _plant(args: argparse.Namespace) -> int:
    import signal
    import time

    from piezolin import profiles, sim

    profile = profiles.get(args.profile)
    given = {k: v for k, v in vars(args).items() if v is not None}
    own = {o.dest for o in profile.plant_options}
    wrong = [o.flag for name in profiles.names() if name != profile.name for o in profiles.get(name).plant_options
             if o.dest in given and o.dest not in own]
    if wrong:
        raise ValueError(f"{', '.join(dict.fromkeys(wrong))}: not an option of the {profile.name} profile's node")
    overrides: dict[str, object] = dict(sim.IDEAL) if args.ideal else {}
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.saturate_v is not None:
        overrides["amp_limit_v"] = args.saturate_v
    if args.bending is not None:
        overrides["bending"] = args.bending
    options = profile.node_options({k: given[k] for k in own if k in given}, args.seed)
    node_id = args.node_id if args.node_id is not None else profile.default_node_id

    if args.random is not None and args.config:
        raise ValueError("--random and --config both describe the plant: give one")
    if args.random_hysteresis is not None and args.random is None:
        raise ValueError("--random-hysteresis needs --random SEED")
    if args.random_rate_hz is not None and args.random is None:
        raise ValueError("--random-rate-hz needs --random SEED")
    random_rate_hz = args.random_rate_hz or getattr(args, "rate_hz", None) or 10_000.0

    channels = 1 if args.channels is None else args.channels
    if not 1 <= channels <= profile.max_axes:
        raise ValueError(f"--channels {channels}: the {profile.name} profile's node drives 1 to {profile.max_axes} "
                         "axes")

    def make_plant(k: int) -> sim.Plant:
        """Axis ``k``'s plant (0: the first); the axes' seeds differ."""
        own = dict(overrides)
        if k:
            own["seed"] = (args.seed if args.seed is not None else 0) + k
        if args.config:
            return sim.Plant.from_toml(args.config, **own)
        if args.random is not None:
            params = sim.Plant.random_params(args.random + k, rate_hz=random_rate_hz,
                                             hysteresis=args.random_hysteresis)
            return sim.Plant(**{**params, **own})
        return sim.Plant(**own)

    def node() -> sim.Node:
        plants = [make_plant(k) for k in range(channels)]
        return profile.make_node(plants[0] if channels == 1 else plants, node_id, time.monotonic(), **options)

    node()  # validate the configuration before listening
    if args.cpu is not None:
        from piezolin._native import pin_cpu
        from piezolin.checks import cpu_refusal

        refused = cpu_refusal(args.cpu)
        if refused is not None:
            raise ValueError(f"--cpu {args.cpu}: {refused}")
        print(f"piezolin plant: {pin_cpu(args.cpu)}", file=sys.stderr, flush=True)

    def session_end(node: sim.Node) -> None:
        # What the node was left at, for whoever watches the plant (the tests do).
        print(f"piezolin plant: session ended: {node.describe()}", flush=True)

    server = sim.SocketcandServer(node, port=args.port, keep_node=profile.node_outlives_session,
                                  inject=list(args.inject_line or []), on_session_end=session_end)
    signal.signal(signal.SIGTERM, lambda *_: server.stop())
    signal.signal(signal.SIGINT, lambda *_: server.stop())
    print(f"piezolin plant: listening on {sim.LOOPBACK}:{server.port} (socketcand, {profile.name} profile, "
          f"node 0x{node_id:02X})", flush=True)
    server.serve(max_seconds=args.max_seconds)
    print("piezolin plant: stopped", flush=True)
    return 0


def _run(args: argparse.Namespace) -> int:
    from piezolin import config, daemon, notify

    cfg = config.load(args.config)
    if args.rt:
        cfg.daemon["rt"] = True
    if args.cpu is not None:
        cfg.daemon["cpu"] = args.cpu
    if args.duration is not None and not args.duration > 0:
        raise config.ConfigError(f"--duration must be > 0 s, got {args.duration}")
    if cfg.loop.delay_s > 0:
        live = cfg.reference["kind"] == "socket"
        print(f"piezolin run: complete compensator, prefilter delay {cfg.loop.delay_s * 1e3:.3g} ms: "
              + ("the live reference is followed that late" if live else "the reference is previewed by it"),
              file=sys.stderr)
    # The status line redraws itself with a carriage return: on a terminal only, never in a
    # log or the journal.
    stream = sys.stderr if sys.stderr.isatty() and not args.quiet else None
    out = daemon.run(cfg, duration_s=args.duration, record_path=args.record, status_stream=stream,
                     on_ready=lambda: print(daemon.READY_LINE, file=sys.stderr, flush=True),
                     notifier=notify.from_environment())
    if stream is not None:
        stream.write("\n")
    print(daemon.summary(out), file=sys.stderr if out.exit_code else sys.stdout)
    return out.exit_code


def _status(args: argparse.Namespace) -> int:
    from piezolin import status

    if not (math.isfinite(args.interval) and args.interval > 0):
        raise ValueError(f"--interval must be a finite number of s > 0, got {args.interval}")
    if args.count is not None and args.count < 1:
        raise ValueError(f"--count must be >= 1, got {args.count}")
    path = args.socket or status.DEFAULT_SOCKET
    try:
        if args.plot:
            status.plot(path, args.interval, args.count)
        elif args.watch:
            status.watch(path, args.interval, args.count, args.json)
        else:
            s = status.ask(path)
            print(json.dumps(s, indent=2) if args.json else status.describe(s, path))
    except (status.NoDaemon, RuntimeError) as e:
        print(f"piezolin status: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        pass
    return 0


def _profile_help(what: str) -> str:
    from piezolin import profiles

    return f"the link {what}: " + "; ".join(
        f"{n} ({profiles.get(n).description}{', default' if n == profiles.DEFAULT else ''})" for n in profiles.names())


def build_parser() -> argparse.ArgumentParser:
    from piezolin import profiles
    from piezolin.model_file import FAMILIES
    from piezolin.selection import AUTO

    parser = argparse.ArgumentParser(
        prog="piezolin", description="Open-loop hysteresis compensation for piezo actuators."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="piezolin end to end on the simulated actuator",
                       description="Without --paper: calibrates the complete model with `piezolin calibrate`, then "
                                   "compares uncompensated, hysteresis-only and complete compensation on a sine, a "
                                   "step held 60 s and a 0.1-20 Hz sweep (about 8 minutes). With --paper: the "
                                   "paper's experiment (a Bouc-Wen model identified from a sine, the sine tracked). "
                                   "With --xy: a raster on a coupled XY actuator through the daemon (about 5 minutes).")
    d.add_argument("--out", default="demo-out", help="directory for report and figures (default: demo-out)")
    d.add_argument("--quick", action="store_true",
                   help="shorter holds and sweep (about 3 minutes); with --xy 20 lines at 2 kHz (about 3 minutes)")
    d.add_argument("--paper", action="store_true", help="the paper's experiment (default 0.1 Hz, as in the paper)")
    d.add_argument("--xy", action="store_true",
                   help="a 60 µm raster at 10 lines/s on a coupled XY actuator through the daemon at 5 kHz over CAN FD "
                        "(--quick: 20 lines, 2 kHz)")
    d.add_argument("--frequency", type=float, default=None, help="with --paper: reference frequency in Hz")
    d.add_argument("--ideal-plant", action="store_true",
                   help="with --paper: plant without creep, dynamics and noise")
    d.add_argument("--periods", type=float, default=None, help="with --paper: periods per run (default: 3)")
    d.add_argument("--profile", choices=profiles.names(), default=None,
                   help=_profile_help("the demo's daemon speaks to the simulated plant"))
    d.set_defaults(func=_demo)

    i = sub.add_parser("identify", help="fit the Bouc-Wen model to a measured (u, y) record",
                       description="Fits the model and writes it; exits 3 if the model is not usable as a "
                                   "compensator (not invertible, or NRMSE above 0.1), saying why.")
    i.add_argument("record", help="CSV with columns u_v and y_um (others ignored), or .npz with those arrays")
    i.add_argument("--out", required=True, help="TOML parameter file to write (read by `piezolin run`)")
    i.add_argument("--plot", help="PNG of measured and model loops")
    g = i.add_mutually_exclusive_group()
    g.add_argument("--n", type=float, default=None, help="hold the exponent n at this value (default 1)")
    g.add_argument("--free-n", action="store_true", help="estimate the exponent n too")
    i.add_argument("--fs", type=float, default=None, help="the record's sample rate in Hz (for --creep, --dynamics)")
    i.add_argument("--creep", action="store_true", help="identify creep too (the record needs a hold of 10 s)")
    i.add_argument("--dynamics", action="store_true", help="identify the lag and a bending mode (from a step)")
    i.set_defaults(func=_identify)

    p = sub.add_parser("plant", help="serve the simulated amplifier and cantilever over socketcand on 127.0.0.1")
    p.add_argument("--port", type=int, default=29536, help="TCP port on 127.0.0.1 (0: any free port; default 29536)")
    p.add_argument("--config", help="TOML file with a [plant] table (default: the default plant)")
    p.add_argument("--ideal", action="store_true", help="no creep, dynamics, amplifier limits or sensor noise")
    p.add_argument("--random", type=int, default=None, metavar="SEED",
                   help="a random asymmetric actuator (piezolin.sim.Plant.random: field-dependent gain, asymmetric "
                        "loops, irregular creep, lag, dead time, a bending mode below a tenth of the rate), the "
                        "same for the same SEED and rate")
    p.add_argument("--random-rate-hz", type=float, default=None, metavar="HZ",
                   help="with --random: the daemon's rate the actuator is drawn for (its dead time is 0-3 ticks; "
                        "default: --rate-hz where the profile has it, else 10000)")
    p.add_argument("--random-hysteresis", choices=("generalized-bouc-wen", "plays"), default=None,
                   help="with --random: its hysteresis (default: either, drawn)")
    p.add_argument("--profile", choices=profiles.names(), default=profiles.DEFAULT,
                   help=_profile_help("its node speaks"))
    p.add_argument("--node-id", type=lambda x: int(x, 0), default=None,
                   help="CANopen node id (default: the profile's, " + ", ".join(
                       f"0x{profiles.get(n).default_node_id:02X} for {n}" for n in profiles.names()) + ")")
    p.add_argument("--seed", type=int, default=None, help="noise and fault seed")
    p.add_argument("--channels", type=int, default=None, metavar="N",
                   help="axes behind the node: N plants, plant k on the node's output and input k (1 to 4; the "
                        "piezolin profile's several over CAN FD; with --seed or --random, plant k's seed is "
                        "SEED + k - 1; default 1)")
    p.add_argument("--saturate-v", type=float, default=None, help="fault: amplifier rails at this voltage")
    added: set[str] = set()
    for name in profiles.names():
        group = p.add_argument_group(f"the {name} profile's node")
        for option in profiles.get(name).plant_options:
            if option.dest not in added:  # an option two profiles share is added once
                added.add(option.dest)
                group.add_argument(option.flag, dest=option.dest, **option.kwargs)
    p.add_argument("--inject-line", type=_parse_injection, action="append",
                   help="fault: write TEXT (backslash escapes allowed) to the client as it is, SECONDS after it "
                        "connected: SECONDS:TEXT (repeatable)")
    p.add_argument("--bending", type=_parse_bending, default=None, metavar="FREQ:ZETA",
                   help="the cantilever's first bending mode, e.g. 800:0.02 (default: none)")
    p.add_argument("--max-seconds", type=float, default=None, help="stop after this long (default: until SIGTERM)")
    p.add_argument("--cpu", type=int, default=None,
                   help="run on this CPU only (beside a daemon pinned to another: [daemon] cpu)")
    p.set_defaults(func=_plant)

    r = sub.add_parser("run", help="run the real-time compensator daemon against an amplifier",
                       description="Runs the daemon until a stop (the safe ramp to 0 V, then NMT stop). Under a "
                                   "service manager ($NOTIFY_SOCKET, systemd's Type=notify) it sends READY=1 once "
                                   "operational, WATCHDOG=1 from its tick loop (every quarter of $WATCHDOG_USEC), "
                                   "STATUS= every status period and STOPPING=1 when the ramp begins.")
    r.add_argument("config", help="TOML configuration ([bus], [daemon], [amplifier], [model], [reference], [record])")
    r.add_argument("--duration", type=float, default=None, help="stop (with the safe ramp) after S seconds")
    r.add_argument("--record", default=None, help="write the per-tick record (.npz) here (overrides [record] path)")
    r.add_argument("--quiet", action="store_true", help="no live status line")
    r.add_argument("--rt", action="store_true",
                   help="ask for SCHED_FIFO, mlockall (and --cpu); says plainly if refused, then runs without")
    r.add_argument("--cpu", type=int, default=None,
                   help="pin the loop to this CPU (with or without --rt; overrides [daemon] cpu)")
    r.set_defaults(func=_run)

    c = sub.add_parser("calibrate", help="identify the complete model (hysteresis, creep, dynamics) in one run")
    c.add_argument("config", help="the daemon's TOML configuration ([model] and [reference] are ignored)")
    c.add_argument("--out", required=True, help="model file to write (TOML, for [model] file = ...)")
    c.add_argument("--plot", default=None, help="PNG of the calibration record, the model and its error")
    c.add_argument("--hold-s", type=float, default=120.0,
                   help="length of the creep holds in s (10..180; default 120: a 6.7-minute run)")
    c.add_argument("--amplitude-v", type=float, default=None, help="sine amplitude in V (default: the voltage limit)")
    c.add_argument("--creep-tail-s", type=float, default=10_000.0,
                   help="extrapolate the logarithmic creep law to this time constant in s (default 10000; 0: only "
                        "as far as the holds show it)")
    c.add_argument("--model", choices=(AUTO, *FAMILIES), default=AUTO,
                   help="the hysteresis family (default auto: every family fitted, validated on the held-out part, "
                        "the simplest within 10%% of the lowest error kept)")
    c.add_argument("--dead-time", action=argparse.BooleanOptionalAction, default=True,
                   help="fit a pure delay with the lag (default; --no-dead-time: the lag alone, which then takes "
                        "the delay)")
    c.add_argument("--axis", default=None, metavar="NAME",
                   help="of a configuration of [[axis]] tables: the axis to calibrate (the others rest at 0 V)")
    c.set_defaults(func=_calibrate)

    cp = sub.add_parser("coupling", help="the axes' cross-coupling from one calibration record per axis",
                        description="Identifies the coupling matrix K (sensor i reads sum_j K[i][j] z_j) from the "
                                    "records `piezolin calibrate CONFIG --axis NAME` wrote, one per axis, and writes "
                                    "it for [coupling] file = ...")
    cp.add_argument("records", nargs="+", help="one record per axis (NAME.calibration.npz), each driving its axis")
    cp.add_argument("--out", required=True, help="the coupling file to write (TOML)")
    cp.set_defaults(func=_coupling)

    rp = sub.add_parser("report", help="metrics and figures of a recorded run")
    rp.add_argument("record", help="a record written by `piezolin run` (.npz)")
    rp.add_argument("--vs", help="another record to compare with")
    rp.add_argument("--out", required=True, help="directory for report.json and figures")
    rp.add_argument("--frequency", type=float, default=None, help="reference frequency (default: from the record)")
    rp.add_argument("--window", metavar="START:END", default=None,
                    help="only the steady periods between START and END s of the run, every tick in the figures")
    rp.set_defaults(func=_report)

    from piezolin.status import DEFAULT_SOCKET

    st = sub.add_parser("status", help="ask a running daemon what it is doing (its control socket)",
                        description="Asks the daemon at SOCKET ([daemon] socket, or a live reference's [reference] "
                                    "socket) for its phase, rate, ticks, missed ticks, lateness, last reference, "
                                    "voltage and reading, and its record. Exits 1 if no daemon answers there (with "
                                    "--watch: once it no longer does).")
    st.add_argument("socket", nargs="?", default=None, help=f"the daemon's control socket (default {DEFAULT_SOCKET})")
    st.add_argument("--json", action="store_true", help="the reply as JSON (with --watch: one object per line)")
    view = st.add_mutually_exclusive_group()
    view.add_argument("--watch", action="store_true", help="a line every --interval s until Ctrl-C")
    view.add_argument("--plot", action="store_true",
                      help="a live plot of reference and reading (matplotlib, needs a display)")
    st.add_argument("--interval", type=float, default=1.0, help="refresh period of --watch and --plot in s (default 1)")
    st.add_argument("--count", type=int, default=None, help="with --watch or --plot: stop after N replies")
    st.set_defaults(func=_status)

    rc = sub.add_parser("recover", help="make the .npz record from the rows file a killed `piezolin run` left")
    rc.add_argument("rows", help="the rows file (RECORD.npz.rows, streamed during the run)")
    rc.add_argument("--out", default=None, help="record to write (default: the rows file's name without .rows)")
    rc.set_defaults(func=_recover)
    return parser


#: The commands that make a model from a record, and their exit code when the record cannot
#: give one (too short, without the excitation a part needs, saturated, its readings missing).
MODEL_COMMANDS = ("identify", "calibrate")
EXIT_NO_MODEL = 3


def main(argv: Sequence[str] | None = None) -> int:
    from piezolin._native import IdentificationError, InputError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (InputError, IdentificationError) as e:
        if args.command not in MODEL_COMMANDS:
            print(f"piezolin {args.command}: error: {e}", file=sys.stderr)
            return 2
        print(f"piezolin {args.command}: no model written: {e}", file=sys.stderr)
        return EXIT_NO_MODEL
    except (ValueError, RuntimeError, OSError) as e:  # ParameterError and the rest
        print(f"piezolin {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
