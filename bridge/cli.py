"""The ``quadlink`` command line.

    quadlink run SCENARIO [--controller NAME] [--out DIR] [--seed N] [--set key.path=value ...] [--mode inprocess]
                 [--no-figures]
    quadlink validate SCENARIO [--set ...]
    quadlink export RUN_DIR --csv [--all] [--out PATH]   (the binary logs as CSV, %.17g)
    quadlink compare SCENARIO --controllers robust,nominal,px4_pid [--out DIR] [--seed N] [--set ...]
    quadlink sim | autopilot | offboard | proxy ...   (MAVLink programs, see their --help)
    quadlink bench [--quick] [--json [PATH]]    (speed ratios measured side by side)
    quadlink campaign SCENARIO --samples N --vary KEY=uniform(A,B) ... --out DIR   (Monte-Carlo on Dask)
    quadlink replicate [--out DIR] [--quick]    (every experiment of the paper's Section 5, one document)

Exit codes: 0 every expectation holds, 1 the run completed but an expectation
failed (or it crashed/failed), 2 bad input (the message names file, key path,
what was found and what was expected), 130 interrupted.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Sequence

CONTROLLERS = ("robust", "nominal", "px4_pid")
EXIT_BAD_INPUT = 2


def _scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario YAML file (see scenarios/)")
    p.add_argument("--seed", type=int, help="override the scenario's seed")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY.PATH=VALUE",
                   help="override one scenario value, e.g. --set wind.speed_kmh=30 (repeatable)")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="quadlink", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="fly a scenario closed loop and write its report")
    _scenario_args(run)
    run.add_argument("--controller", choices=CONTROLLERS, help="override the scenario's controller")
    run.add_argument("--out", help="output directory (default runs/<scenario>-<controller>-<timestamp>)")
    run.add_argument("--mode", choices=("inprocess", "mock", "px4"), default="inprocess",
                     help="inprocess: simulator and controller in this process; mock: simulator, mock autopilot "
                          "and offboard companion as three processes over MAVLink on loopback; px4: simulator "
                          "and companion against a PX4 SITL you started (README)")
    run.add_argument("--interface", choices=("actuators", "rates"), default=None,
                     help="companion interface (mock/px4): actuators (PX4 <= v1.13) or rates (v1.14+)")
    run.add_argument("--free-run", action="store_true",
                     help="px4 mode: PX4 built without lockstep (px4_sitl_nolockstep): real-time simulator")
    run.add_argument("--px4-sitl", metavar="LAUNCHER", default=None,
                     help="px4 mode: start PX4 with this launcher (default: $QUADLINK_PX4_SITL; without either, "
                          "attach to a PX4 you started)")
    run.add_argument("--attach", action="store_true",
                     help="px4 mode: attach to a running PX4 (instance --px4-instance) even if $QUADLINK_PX4_SITL is set")
    run.add_argument("--v1.15", dest="px4_v115", action="store_true",
                     help="px4 mode: PX4 v1.15 (lockstep; rates interface only)")
    run.add_argument("--px4-instance", type=int, default=None, metavar="N",
                     help="px4 mode: PX4 instance (ports 4560+N, 14540+N); default a free one, or 0 when attaching")
    run.add_argument("--sim-speed", type=float, default=0.0, metavar="X",
                     help="px4 mode, lockstep: simulated time per wall time (default 0: as fast as PX4 and the "
                          "companion go; the simulator waits for the companion's answers either way)")
    run.add_argument("--mixer", choices=("quad_x", "quad_w"), default="quad_x",
                     help="px4 mode, actuators interface: the mixer of the attached PX4's airframe "
                          "(quad_x: quadlink's airframe; quad_w: PX4's iris)")
    run.add_argument("--cpu", default="off", metavar="off|auto|N",
                     help="mock/px4 mode: where the lockstep chain runs once it flies (default off: wherever the "
                          "scheduler puts it; auto: one free CPU, claimed for the run, ~1.3x as fast here; N: "
                          "CPU N). auto and N are opt-in: docs/architecture.md, 'One CPU for the chain'")
    run.add_argument("--no-progress", action="store_true", help="no progress bar even on a terminal")
    run.add_argument("--no-figures", action="store_true",
                     help="write the report without its PNG figures (the log keeps every series)")
    exp = sub.add_parser("export", help="write a run's binary logs (log.f64, ...) as CSV")
    exp.add_argument("run_dir", metavar="RUN_DIR", help="a run directory (or one .f64 log)")
    exp.add_argument("--csv", action="store_true", required=True,
                     help="CSV: the log's column names as the header, every value %%.17g (exact), one row a line")
    exp.add_argument("--all", action="store_true",
                     help="every log of the run directory (log, and sim_truth/offboard for MAVLink runs), "
                          "each to NAME.csv")
    exp.add_argument("--out", metavar="PATH", default=None,
                     help="the CSV file (default RUN_DIR/log.csv); with --all, or an existing directory: the "
                          "directory the CSVs go to (default RUN_DIR)")
    val = sub.add_parser("validate", help="check a scenario file and exit")
    _scenario_args(val)
    cmp_ = sub.add_parser("compare", help="fly one scenario with several controllers on the identical plant")
    _scenario_args(cmp_)
    cmp_.add_argument("--controllers", default="robust,nominal,px4_pid",
                      help="comma-separated controllers (default robust,nominal,px4_pid)")
    cmp_.add_argument("--out", help="output directory (default runs/compare-<scenario>-<timestamp>)")
    cmp_.add_argument("--no-progress", action="store_true")
    for name in ("sim", "autopilot", "offboard", "proxy"):
        sub.add_parser(name, help=f"MAVLink {name} program (quadlink {name} --help)", add_help=False)
    sub.add_parser("bench", help="benchmark: speed ratios measured side by side", add_help=False)
    sub.add_parser("campaign", help="Monte-Carlo campaign of a scenario on Dask (quadlink campaign --help)",
                   add_help=False)
    sub.add_parser("replicate", help="fly every experiment of the paper's Section 5 and write replication.md "
                                     "(quadlink replicate --help)", add_help=False)
    return ap


def _load(args: argparse.Namespace):
    from .scenario import load_scenario

    overrides = list(args.overrides)
    name = getattr(args, "controller", None)
    if name:
        # before the user's --set, so that they are validated against the controller that flies
        mode = "open_loop" if name == "px4_pid" else "speed_loop"
        overrides = [f"controller.name={name}", f"esc.mode={mode}"] + overrides
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    return load_scenario(args.scenario, overrides)


def _return_freed_memory_to_the_os() -> None:
    """glibc: allocations from 1 MiB up are mmapped and given back when freed.

    Its default threshold adapts upwards after the first large free, after which a long flight's
    summary columns (MBs each) land on the heap and the process keeps their pages. A no-op elsewhere.
    """
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").mallopt(-3, 1 << 20)  # M_MMAP_THRESHOLD
    except (OSError, AttributeError):
        pass


def entry() -> None:
    """The ``quadlink`` program: ``main()``, then, after ``quadlink run``, out without the interpreter's
    teardown. A run has closed every file and process it opened by then; the teardown of numba's and
    matplotlib's modules would add ~0.2-0.3 s to every run for nothing. Other commands (a campaign's
    Dask cluster, say) exit normally."""
    code = main()
    if sys.argv[1:2] != ["run"]:
        raise SystemExit(code)
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except OSError:  # a closed pipe: nothing more can be said
        pass
    os._exit(code if isinstance(code, int) else 1)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    _return_freed_memory_to_the_os()
    if argv and argv[0] in ("sim", "autopilot", "offboard", "proxy", "bench", "campaign", "replicate"):
        return _delegate(argv[0], argv[1:])
    args = _parser().parse_args(argv)
    if args.command == "export":
        return _export(args)
    from .scenario import ScenarioError

    try:
        scenario = _load(args)
        if args.command == "compare":
            names = [c.strip() for c in args.controllers.split(",") if c.strip()]
            bad = [c for c in names if c not in CONTROLLERS]
            if bad or not names:
                raise ScenarioError(args.scenario, "--controllers", args.controllers,
                                    f"a comma-separated list of {', '.join(CONTROLLERS)}")
    except ScenarioError as e:
        print(f"quadlink: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as e:
        print(f"quadlink: {args.scenario}: {e.strerror or e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.command == "validate":
        print(f"{args.scenario}: ok ({scenario.name}: {scenario.controller.name} controller, "
              f"{scenario.duration_s:g} s, wind {scenario.wind.model})")
        return 0
    if args.command == "run":
        from .cpu_affinity import parse_cpu_policy
        from .runner import run_inprocess

        try:  # checked in every mode (a wrong value is wrong input), used by the MAVLink modes
            cpu = parse_cpu_policy(args.cpu)
        except ValueError as e:
            print(f"quadlink: --cpu: {e}", file=sys.stderr)
            return EXIT_BAD_INPUT
        prog = False if args.no_progress else None
        if args.mode == "mock":
            from .mock_run import run_mock

            res = run_mock(scenario, args.out, progress=prog, interface=args.interface or "actuators",
                           figures=not args.no_figures, cpu=cpu)
        elif args.mode == "px4":
            from .mock_run import run_px4
            from .px4_sitl import default_launcher

            launcher = None if args.attach else (args.px4_sitl or default_launcher())
            interface = args.interface or ("actuators" if args.free_run else "rates")
            if args.px4_v115 and interface == "actuators":
                print("quadlink: --v1.15: PX4 v1.14+ removed actuator setpoints over MAVLink; use --interface rates",
                      file=sys.stderr)
                return EXIT_BAD_INPUT
            res = run_px4(scenario, args.out, progress=prog, interface=interface, free_run=args.free_run,
                          launcher=launcher, version="v1.15" if args.px4_v115 else "v1.13",
                          instance=args.px4_instance, mixer=args.mixer, speed=args.sim_speed,
                          figures=not args.no_figures, cpu=cpu)
        else:
            res = run_inprocess(scenario, args.out, progress=prog, figures=not args.no_figures)
        _print_result(res.summary, res.out_dir)
        return res.exit_code
    if args.command == "compare":
        from .compare import run_comparison

        out, code = run_comparison(scenario, names, args.out, progress=False if args.no_progress else None)
        print(f"comparison written to {out / 'compare.md'}")
        return code
    return EXIT_BAD_INPUT


def _export(args: argparse.Namespace) -> int:
    """``quadlink export RUN_DIR --csv [--all] [--out PATH]``: binary logs -> CSV; 2 when there is none."""
    from .logging import LOG_FILE, LOG_SUFFIX, RUN_LOGS, columns_path, export_csv

    src = Path(args.run_dir)
    if src.is_file() and src.suffix == LOG_SUFFIX:
        run_dir, names = src.parent, [src.name]
    elif src.is_dir():
        run_dir = src
        names = [n for n in RUN_LOGS if (src / n).exists()] if args.all else [LOG_FILE]
    else:
        print(f"quadlink export: {src}: not a run directory or a {LOG_SUFFIX} log", file=sys.stderr)
        return EXIT_BAD_INPUT
    missing = [n for n in names if not (run_dir / n).exists() or not columns_path(run_dir / n).exists()]
    if missing or not names:
        print(f"quadlink export: {run_dir}: no binary log {', '.join(missing or [LOG_FILE])} "
              f"(with its {columns_path(LOG_FILE).name})", file=sys.stderr)
        return EXIT_BAD_INPUT
    out = Path(args.out) if args.out else None
    to_dir = out is None or args.all or len(names) > 1 or out.is_dir()
    code = 0
    for name in names:
        dst = ((out or run_dir) / (Path(name).stem + ".csv")) if to_dir else out
        try:
            dst.parent.mkdir(parents=True, exist_ok=True)
            rows = export_csv(run_dir / name, dst)
        except (OSError, ValueError) as e:
            print(f"quadlink export: {run_dir / name}: {e}", file=sys.stderr)
            code = 1
            continue
        print(f"{dst}: {rows} rows (from {run_dir / name})")
    return code


def _print_result(s: dict, out: Path) -> None:
    fe = s.get("final_position_error_m")
    fe_txt = f"{1000 * fe:.1f} mm" if isinstance(fe, (int, float)) else "n/a"
    verdict = "PASS" if s.get("pass") else "FAIL"
    print(f"{s['scenario']} / {s['controller']}: {s['status']}, final position error {fe_txt}, "
          f"{s.get('real_time_factor') or 0:.2f}x real time -> {verdict}")
    for r in s.get("expect", []):
        print(f"  {'ok  ' if r['pass'] else 'FAIL'} {r['metric']} = {r['value']} ({r['op']} {r['limit']})")
    if s.get("error"):
        print(f"  error: {s['error']}")
    print(f"report: {out / 'report.md'}")


def _delegate(command: str, argv: list[str]) -> int:
    if command == "bench":
        from .bench import main as bench_main

        return bench_main(argv)
    if command == "campaign":
        from .campaign import main as campaign_main

        return campaign_main(argv)
    if command == "replicate":
        from .replicate import main as replicate_main

        return replicate_main(argv)
    if command == "sim":
        from .mavlink.sim_server import cli_main
    elif command == "autopilot":
        from .mavlink.autopilot_server import cli_main
    elif command == "proxy":
        from .mavlink.proxy import cli_main
    else:
        from .mavlink.offboard import cli_main
    return cli_main(argv)


if __name__ == "__main__":
    entry()
