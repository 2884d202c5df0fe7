"""The ``delayshield`` command.

Exit codes
----------
0  success (for ``reproduce``: the compensated run stayed safe for all steps)
1  the run completed but the safety claim failed (compensated run unsafe or out of
   permissive inputs)
2  usage error (bad arguments)
3  the library refused the configuration (a :class:`DelayShieldError`: a malformed sweep
   file or ``rollouts.csv``, a size above the limits of :mod:`delayshield.limits` without
   ``--force``, another sweep holding the output folder's lock, ...)
4  an output could not be written or an input file (the sweep file) read (``OSError``)

Scenario, solver and study names are read from their registries
(:data:`delayshield.systems.SCENARIOS`, :data:`delayshield.shield.SOLVER_NAMES`,
:data:`delayshield.experiments.studies.STUDIES`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from collections.abc import Sequence
from typing import Any

from . import __version__
from .errors import DelayShieldError
from .limits import allow_large

__all__ = ["main"]

EXIT_OK, EXIT_UNSAFE, EXIT_USAGE, EXIT_ERROR, EXIT_IO = 0, 1, 2, 3, 4
_DEFAULT_FRAMES = 150  # --animate-frames


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {value}")
    return value


def _positive_int(text: str) -> int:
    value = _non_negative_int(text)
    if value == 0:
        raise argparse.ArgumentTypeError("expected a positive integer, got 0")
    return value


def _out_dir(text: str) -> str:
    if not text.strip():
        raise argparse.ArgumentTypeError("expected a directory, got an empty string")
    return text


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {text}")
    return value


def _build_parser() -> argparse.ArgumentParser:
    from .experiments.studies import STUDIES
    from .shield import SOLVER_NAMES
    from .systems import SCENARIOS

    parser = argparse.ArgumentParser(
        prog="delayshield",
        description=(
            "Safe control under computation delay: a high-order discrete-time CBF shield with "
            "Mita's delay compensation (predictor + nominal controller + shield)."
        ),
        epilog=(
            "exit codes: 0 success, 1 safety claim failed (e.g. the compensated run left the "
            "safe set), 2 usage error, 3 configuration refused by the library (including "
            "sizes above the documented limits without --force, and an output folder locked "
            "by another sweep), 4 a file could not be read or written (e.g. a missing sweep "
            "file)"
        ),
    )
    parser.add_argument("--version", action="version", version=f"delayshield {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    rep = sub.add_parser(
        "reproduce",
        help="reproduce the paper's Section 5 unicycle example (Figs. 2-4)",
        description=(
            "Simulate the paper's unicycle example (x0 = (-5.5, 0.5, 0), T = 0.05, "
            "H = -25 y - 10 theta, alpha_j(l) = 0.5 l) with the proposed delay-compensated "
            "safe controller and without compensation. Writes fig2_trajectory.png, "
            "fig3_theta_sh.png, fig4_uncompensated.png and summary.json to --out; with "
            "--animate also reproduction.gif (both runs moving, with the unsafe disc and the "
            "shield's activity)."
        ),
        epilog="exit code 0 when the compensated run is safe for all steps, 1 otherwise",
    )
    rep.add_argument("--out", required=True, type=_out_dir, metavar="DIR",
                     help="directory for figures and JSON")
    rep.add_argument("--steps", type=_non_negative_int, default=600, metavar="N",
                     help="closed-loop steps (default: 600)")
    rep.add_argument("--tau", type=_non_negative_int, default=1, metavar="K",
                     help="computation delay in sampling periods (default: 1, as in the paper)")
    rep.add_argument("--T", dest="T", type=_positive_float, default=0.05, metavar="SECONDS",
                     help="sampling period T (default: 0.05)")
    rep.add_argument("--json", action="store_true",
                     help="print the summary as JSON on stdout instead of a text report")
    _add_animation_options(rep, "reproduction.gif")
    _add_force_option(rep)
    run = sub.add_parser(
        "run",
        help=f"run a ready-made scenario ({', '.join(SCENARIOS)})",
        description=(
            "Simulate a scenario with the delay-compensated safe controller and without "
            "compensation; writes trajectory.png, shield_activity.png and summary.json "
            "({\"compensated\": RUN, \"uncompensated\": RUN}) to --out, and with --animate "
            "trajectory.gif (both runs moving, with the obstacles and the shield's activity). "
            f"Scenarios: {', '.join(SCENARIOS)} (delayshield.systems)."
        ),
        epilog="exit code 0 when the compensated run is safe for all steps, 1 otherwise",
    )
    run.add_argument("scenario", choices=list(SCENARIOS), help="which scenario")
    run.add_argument("--out", required=True, type=_out_dir, metavar="DIR",
                     help="directory for figures and JSON")
    run.add_argument("--tau", type=_non_negative_int, default=2, metavar="K",
                     help="computation delay in sampling periods (default: 2)")
    run.add_argument("--steps", type=_non_negative_int, default=None, metavar="N",
                     help="closed-loop steps (default: the scenario's)")
    run.add_argument("--solver", default="auto", choices=list(SOLVER_NAMES),
                     help="back-end of the shield's projection (default: auto)")
    run.add_argument("--margin", type=float, default=0.0, metavar="DELTA",
                     help="robust margin: require psi_r >= DELTA (default: 0)")
    run.add_argument("--json", action="store_true",
                     help="print the summary as JSON on stdout instead of a text report")
    _add_animation_options(run, "trajectory.gif")
    _add_force_option(run)
    sw = sub.add_parser(
        "sweep",
        help="run a parameter sweep from a TOML file (grid x Monte Carlo, resumable)",
        description=(
            "Run every configuration of the [grid] table of CONFIG.toml (modes, tau, alphas, "
            "T, mismatch, disturbance, delay_mismatch, margin) on every initial state of "
            "[initial_states]. One CSV row per rollout is appended to DIR/rollouts.csv as it "
            "finishes; --resume continues an interrupted sweep. Aggregates per configuration go "
            "to DIR/aggregates.json and DIR/aggregates.md. See delayshield.experiments.config "
            "for the file format."
        ),
        epilog=("exit code 0 on success, 3 when the configuration or a row of a resumed "
                "rollouts.csv is refused or another sweep holds DIR's lock, 4 when CONFIG.toml "
                "cannot be read"),
    )
    sw.add_argument("config", metavar="CONFIG.toml", help="the sweep file")
    _add_execution_options(sw)
    st = sub.add_parser(
        "study",
        help=f"run a shipped study: {', '.join(STUDIES)} (table + figures)",
        description=(
            " ".join(f"{name}: {_first_line(study.__doc__)}" for name, study in STUDIES.items())
            + " Writes study.json, study.md and PNG figures to --out."
        ),
        epilog="exit code 0 on success, 3 when the configuration is refused or another "
               "process holds DIR's lock",
    )
    st.add_argument("name", choices=list(STUDIES), help="which study")
    st.add_argument("--rollouts", type=_positive_int, default=None, metavar="N",
                    help="initial states per configuration (default: the study's)")
    _add_execution_options(st)
    return parser


def _add_animation_options(p: argparse.ArgumentParser, name: str) -> None:
    p.add_argument("--animate", action="store_true",
                   help=f"also write {name}: an animated GIF of both runs with the unsafe set, "
                        "the path (orange where the shield modified the input), the robot and "
                        "a timeline of the shield's activity")
    p.add_argument("--animate-frames", type=_positive_int, default=None, metavar="N",
                   help="at most N frames in the GIF, times subsampled evenly (default: 150; "
                        "needs --animate)")


def _first_line(doc: str | None) -> str:
    return (doc or "").strip().splitlines()[0] if doc and doc.strip() else ""


def _add_force_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--force", action="store_true",
                   help="run even above the documented size limits (steps, rollouts, grid "
                        "points, delay; see delayshield.limits)")


def _add_execution_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, type=_out_dir, metavar="DIR",
                   help="output directory (locked while the command runs)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run in DIR (keeps finished rollouts)")
    p.add_argument("--workers", type=_non_negative_int, default=None, metavar="N",
                   help="local worker processes (default: CPU count; 0 = in this process)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on Dask: 'local:N' starts a local cluster with N workers, "
                        "anything else is a scheduler address (needs the 'dist' extra)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument("--json", action="store_true", help="print the result rows as JSON")
    _add_force_option(p)


def _report(name: str, run: dict[str, object]) -> str:
    unsafe = run["first_unsafe_step"]
    return (
        f"  {name:<14} steps={run['steps']:<4} stop={run['stop_reason']:<20} "
        f"min_h={run['min_h']:+.3e} shield_active_steps={run['shield_active_steps']:<4} "
        f"first_unsafe_step={unsafe if unsafe is not None else '-'} "
        f"final=({', '.join(f'{v:.3g}' for v in run['final_state'])})"  # type: ignore[attr-defined]
    )


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from .experiments.scenario_run import reproduce, write_reproduction

    result = reproduce(steps=args.steps, tau=args.tau, T=args.T)
    paths = write_reproduction(result, args.out, **_animation_kwargs(args))
    header = f"delayshield reproduce: tau={args.tau}, steps={args.steps}, T={args.T:g}"
    return _emit(args.json, header, result.summary(), paths, result.compensated.is_safe)


def _animation_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    frames = _DEFAULT_FRAMES if args.animate_frames is None else args.animate_frames
    return {"animate": args.animate, "animate_frames": frames}


def _emit(as_json: bool, header: str, summary: dict[str, Any], paths: dict[str, Any],
          safe: bool) -> int:
    """Print the summary (JSON or text) and return the exit code of a two-run command."""
    if as_json:
        print(json.dumps(summary, indent=2))
    else:
        print(header)
        print(_report("compensated", summary["compensated"]))
        print(_report("uncompensated", summary["uncompensated"]))
        print("wrote " + ", ".join(str(p) for p in paths.values()))
        print("compensated run safe: " + ("yes" if safe else "NO"))
    return EXIT_OK if safe else EXIT_UNSAFE


def _cmd_run(args: argparse.Namespace) -> int:
    from .experiments.scenario_run import run_scenario, write_scenario_run

    result = run_scenario(args.scenario, args.tau, steps=args.steps, solver=args.solver,
                          margin=args.margin)
    paths = write_scenario_run(result, args.out, **_animation_kwargs(args))
    header = f"delayshield run {args.scenario}: tau={args.tau}, solver={args.solver}"
    return _emit(args.json, header, result.summary(), paths, result.compensated.is_safe)


def _cmd_sweep(args: argparse.Namespace) -> int:
    from .experiments.config import SweepConfig
    from .experiments.sweep import run_sweep
    from .experiments.tables import markdown_table, strict_json

    config = SweepConfig.from_toml(args.config)
    result = run_sweep(config, args.out, resume=args.resume, workers=args.workers,
                       scheduler=args.scheduler, progress=not args.no_progress)
    if args.json:
        print(json.dumps(strict_json(result.aggregates), indent=2))
    else:
        print(f"delayshield sweep {config.name}: {len(result.rows)} rollouts "
              f"({result.skipped} resumed) in {len(result.configurations)} configurations")
        print(markdown_table(result.aggregates), end="")
        print(f"wrote {result.out_dir / 'rollouts.csv'}, {result.out_dir / 'aggregates.json'}, "
              f"{result.out_dir / 'aggregates.md'}")
    return EXIT_OK


def _cmd_study(args: argparse.Namespace) -> int:
    from .experiments.studies import run_study
    from .experiments.tables import markdown_table, strict_json

    result = run_study(args.name, args.out, rollouts=args.rollouts, workers=args.workers,
                       scheduler=args.scheduler, resume=args.resume,
                       progress=not args.no_progress)
    if args.json:
        print(json.dumps(strict_json({"study": result.name, "rows": result.rows}), indent=2))
    else:
        print(f"delayshield study {result.name}:")
        print(markdown_table(result.rows), end="")
        print("wrote " + ", ".join(str(p) for p in result.files.values()))
    return EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``delayshield`` console script; returns the exit code."""
    parser = _build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "animate_frames", None) is not None and not args.animate:
        parser.error("--animate-frames needs --animate")
    commands = {"reproduce": _cmd_reproduce, "run": _cmd_run, "sweep": _cmd_sweep,
                "study": _cmd_study}
    if args.command not in commands:  # pragma: no cover - argparse checks the choices
        parser.error(f"unknown command {args.command!r}")
    try:
        with allow_large() if args.force else contextlib.nullcontext():
            return commands[args.command](args)
    except DelayShieldError as exc:
        print(f"delayshield: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except OSError as exc:
        print(f"delayshield: error: {exc}", file=sys.stderr)
        return EXIT_IO


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
