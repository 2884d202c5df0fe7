"""The ``delayshield`` command.

Exit codes
----------
0    success (for ``reproduce``: the compensated run stayed safe for all steps; for
     ``realtime``: the run stayed safe, every applied input was certified, it was not
     degraded and met the scenario's task where it defines one)
1    the run completed but the safety claim failed (compensated run unsafe or out of
     permissive inputs; ``realtime``: unsafe, an uncertified input was applied, or the
     shield found no permissive input; the outputs are written up to that instant)
2    usage error (bad arguments)
3    the library refused the configuration (a :class:`DelayShieldError`: a malformed sweep
     file or ``rollouts.csv``, a size above the limits of :mod:`delayshield.limits` without
     ``--force``, another sweep holding the output folder's lock, a request the machine
     cannot allocate, ...)
4    an output could not be written or an input file (the sweep file, a scenario file) read
     (``OSError``)
5    ``realtime``: safe and certified, but degraded (the verdict's reasons are printed:
     mostly on the fallback, the nominal never delivered, dead workers, a divergent state)
6    ``realtime``: safe, certified and not degraded, but the scenario's task was not met
7    the run was aborted by an exception (the plant, the nominal or fallback, the worker
     processes, or an unexpected error); what was recorded up to it is written
130  interrupted (Ctrl-C); what was recorded up to it is written

A scenario (``run``, ``check``, ``realtime``, ``study --scenario``, a sweep file's
``scenario``) is a key of :data:`delayshield.systems.SCENARIOS`, ``MODULE:FUNCTION`` or
``FILE.py:FUNCTION`` (:func:`delayshield.systems.resolve_scenario`): a malformed spec or an
unknown name is a usage error (2), a scenario file that does not exist an I/O error (4), and
a module that cannot be imported, a missing function, a function that raises, refuses a
keyword the command sets or does not return a ``Scenario`` a refused configuration (3).

Scenario, solver and study names are read from their registries
(:data:`delayshield.systems.SCENARIOS`, :data:`delayshield.shield.SOLVER_NAMES`,
:data:`delayshield.experiments.studies.STUDIES`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import traceback
import warnings
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

from . import __version__
from .errors import DelayShieldError
from .limits import allow_large
from .systems._resolve import ScenarioFileNotFoundError

__all__ = ["main"]

EXIT_OK, EXIT_UNSAFE, EXIT_USAGE, EXIT_ERROR, EXIT_IO = 0, 1, 2, 3, 4
EXIT_DEGRADED, EXIT_TASK_NOT_MET, EXIT_ABORTED, EXIT_INTERRUPTED = 5, 6, 7, 130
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


def _compute_time(text: str) -> Any:
    from .runtime import parse_compute_time

    try:
        return parse_compute_time(text)
    except DelayShieldError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _nominal_delay(text: str) -> int | str:
    if text.strip().lower() == "auto":
        return "auto"
    try:
        return _positive_int(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(
            f"expected 'auto' or a positive integer, got {text!r}") from None


def _scenario_spec(text: str) -> str:
    """A scenario spec, checked for its form only (resolved by the command)."""
    from .systems._resolve import ScenarioSpecError, parse_scenario_spec

    try:
        parse_scenario_spec(text)
    except ScenarioSpecError as exc:
        raise argparse.ArgumentTypeError(f"invalid choice: {exc}") from None
    return text.strip()


def _vector(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected finite numbers, got {text!r}")
    return values


def _scenario_help(scenarios: Sequence[str]) -> str:
    return (f"a shipped scenario ({', '.join(scenarios)}), or your own: MODULE:FUNCTION (an "
            "importable module, e.g. mypkg.scenarios:make) or FILE.py:FUNCTION (e.g. "
            "my_scenarios.py:make, relative to the current directory), a function returning "
            "a delayshield.systems.Scenario")


_SCENARIO_FORMS = ("SCENARIO is a shipped scenario name, MODULE:FUNCTION or FILE.py:FUNCTION "
                   "(a function returning a delayshield.systems.Scenario; it is called with "
                   "the keywords the command sets, T, alphas, mismatch; see "
                   "examples/my_scenarios.py)")


def _build_parser() -> argparse.ArgumentParser:
    from .experiments.studies import SCENARIO_STUDIES, STUDIES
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
            "file), 5 realtime: safe but degraded, 6 realtime: safe but the scenario's task "
            "not met, 7 the run was aborted by an exception (outputs written up to it), 130 "
            "interrupted (outputs written up to it)"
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
        help=f"run a scenario ({', '.join(SCENARIOS)}, or your own MODULE:FUNCTION or "
             "FILE.py:FUNCTION)",
        description=(
            "Simulate a scenario with the delay-compensated safe controller and without "
            "compensation; writes trajectory.png, shield_activity.png and summary.json "
            "({\"compensated\": RUN, \"uncompensated\": RUN}) to --out, and with --animate "
            "trajectory.gif (both runs moving, with the obstacles and the shield's activity). "
            f"Scenarios: {', '.join(SCENARIOS)} (delayshield.systems). " + _SCENARIO_FORMS
            + "; run calls FUNCTION()."
        ),
        epilog="exit code 0 when the compensated run is safe for all steps, 1 otherwise, 2 "
               "for a malformed SCENARIO, 3 when the scenario cannot be built (import error, "
               "missing function, the function raised or did not return a Scenario), 4 "
               "when a scenario file does not exist or an output cannot be written",
    )
    run.add_argument("scenario", type=_scenario_spec, metavar="SCENARIO",
                     help=_scenario_help(list(SCENARIOS)))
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
            "for the file format. [sweep] scenario is a shipped scenario name, "
            "MODULE:FUNCTION or FILE.py:FUNCTION; a relative FILE.py is relative to the "
            "folder of CONFIG.toml, and FUNCTION is called with the T, alphas and mismatch "
            "of each configuration that the grid sets."
        ),
        epilog=("exit code 0 on success, 3 when the configuration (including its scenario) or "
                "a row of a resumed rollouts.csv is refused or another sweep holds DIR's lock, "
                "4 when CONFIG.toml or its scenario file cannot be read"),
    )
    sw.add_argument("config", metavar="CONFIG.toml", help="the sweep file")
    _add_execution_options(sw)
    st = sub.add_parser(
        "study",
        help=f"run a shipped study: {', '.join(STUDIES)} (table + figures)",
        description=(
            " ".join(f"{name}: {_first_line(study.__doc__)}" for name, study in STUDIES.items())
            + " Writes study.json, study.md and PNG figures to --out. The studies "
            f"{', '.join(SCENARIO_STUDIES)} also run on another scenario (--scenario), from "
            "the initial states of the box --low..--high (default: its x0)."
        ),
        epilog="exit code 0 on success, 2 for a malformed --scenario or a study that does not "
               "take one, 3 when the configuration (including the scenario) is refused or "
               "another process holds DIR's lock, 4 when a scenario file does not exist",
    )
    st.add_argument("name", choices=list(STUDIES), help="which study")
    st.add_argument("--rollouts", type=_positive_int, default=None, metavar="N",
                    help="initial states per configuration (default: the study's)")
    st.add_argument("--scenario", type=_scenario_spec, default=None, metavar="SCENARIO",
                    help=f"studies {', '.join(SCENARIO_STUDIES)} only: run on this scenario "
                         "instead of the unicycle: " + _scenario_help(list(SCENARIOS)))
    st.add_argument("--low", type=_vector, default=None, metavar="X,...",
                    help="with --scenario: lower corner (e.g. --low=-1,0) of the box the "
                         "initial states are drawn from, uniformly (default: the scenario's "
                         "x0)")
    st.add_argument("--high", type=_vector, default=None, metavar="X,...",
                    help="with --scenario: upper corner of that box (default: the "
                         "scenario's x0)")
    _add_execution_options(st)
    _add_check_parser(sub, list(SCENARIOS))
    _add_realtime_parser(sub, list(SCENARIOS))
    _add_ros2_parser(sub, list(SCENARIOS))
    return parser


def _add_check_parser(sub: Any, scenarios: list[str]) -> None:
    ck = sub.add_parser(
        "check",
        help="check a scenario before running it (builds it, x0, nominal, permissive inputs)",
        description=(
            "Build SCENARIO and check it: x0 in C_hat of every barrier, the nominal controller "
            "at x0 (n_u finite entries), the alphas' continuous-time rates, and how often the "
            "permissive set K(x) is empty on samples of C_hat in a state box "
            "(delayshield.validity.check_barrier, a sampled check, not a proof). "
            + _SCENARIO_FORMS + "; check calls FUNCTION()."
        ),
        epilog="exit code 0 when every check passed, 1 when x0 is outside C_hat, the nominal "
               "fails at x0 or a sampled state of C_hat has no permissive input, 2 for a "
               "usage error, 3 when the scenario cannot be built, 4 when a scenario file "
               "does not exist",
    )
    ck.add_argument("scenario", type=_scenario_spec, metavar="SCENARIO",
                    help=_scenario_help(scenarios))
    ck.add_argument("--low", type=_vector, default=None, metavar="X,...",
                    help="lower corner of the sampled state box, e.g. --low=-1,0 (default: "
                         "the bounding box of a short shielded run of the scenario's nominal "
                         "from x0, widened by 10 %% of its width, at least 0.1, on each side)")
    ck.add_argument("--high", type=_vector, default=None, metavar="X,...",
                    help="upper corner of the sampled state box (default: as --low)")
    ck.add_argument("--input-low", type=_vector, default=None, metavar="U,...",
                    help="lower corner of the input box searched for permissive inputs "
                         "(default: the system's input bounds; needed when they are unbounded)")
    ck.add_argument("--input-high", type=_vector, default=None, metavar="U,...",
                    help="upper corner of that input box")
    ck.add_argument("--samples", type=_positive_int, default=2000, metavar="N",
                    help="sampled states (default: 2000)")
    ck.add_argument("--margin", type=float, default=0.0, metavar="DELTA",
                    help="count psi_r >= DELTA as permissive (default: 0)")
    ck.add_argument("--seed", type=int, default=0, metavar="S", help="sampler seed (default: 0)")
    ck.add_argument("--json", action="store_true",
                    help="print the result as JSON on stdout instead of a text report")
    _add_force_option(ck)


_REALTIME_QUANTILE = 0.999  # --nominal-delay auto covers this quantile of the latency ...
_REALTIME_SLACK = 0.05  # ... plus this fraction of the period (min 1 ms): a computation
# starts after its instant's fast stage and must arrive before its slot's fast stage
_REALTIME_SAMPLES = 5000  # samples of --compute-time for --nominal-delay auto
_REALTIME_STATES = 50  # states --nominal-delay auto times the nominal on


def _add_realtime_parser(sub: Any, scenarios: list[str]) -> None:
    rt = sub.add_parser(
        "realtime",
        help="run a scenario with the two-stage real-time runtime (slow nominal, fast shield)",
        description=(
            "Run a scenario with delayshield.runtime: the nominal controller runs "
            "asynchronously (the slow stage, delay tau_h, on the state predicted for the slot "
            "its input is for) and the shield filters the freshest proposal at every "
            "sampling instant on the exactly predicted state (the fast stage, delay tau_s) "
            "and commits it, with certified backups, to a timestamped actuator buffer. "
            "Safety (Prop. 2 with tau_s) does not depend on how long the nominal takes; "
            "tau_h, deadline misses and nominal failures affect performance only. Writes "
            "summary.json, telemetry.csv, telemetry.json and timeline.png to --out. "
            f"Scenarios: {', '.join(scenarios)} (delayshield.systems). " + _SCENARIO_FORMS
            + "; realtime calls FUNCTION(), or FUNCTION(T=SECONDS) with --period."
        ),
        epilog=("exit code 0 when the run stayed safe, every applied input was certified, the "
                "verdict is not degraded and the scenario's task (judged on runs of at least "
                "the scenario's steps) was met; 1 when it was unsafe or uncertified (also "
                "when the shield found no permissive input: the outputs are written up to "
                "that instant); 2 on a usage error; 3 when the library refused the "
                "configuration (including a scenario that cannot be built and sizes above "
                "the limits without --force); 4 when a scenario file does not exist or an "
                "output cannot be written; 5 when safe and certified but degraded (more than "
                "half of the commits on the fallback, the nominal never delivered, dead "
                "worker processes, a divergent state; the reasons are printed); 6 when safe, "
                "certified and not degraded but the task was not met; 7 when the run was "
                "aborted by an exception (the plant, the nominal, the workers; the outputs "
                "are written up to it); 130 when interrupted (Ctrl-C; the outputs are "
                "written up to it)"),
    )
    rt.add_argument("scenario", type=_scenario_spec, metavar="SCENARIO",
                    help=_scenario_help(scenarios))
    rt.add_argument("--nominal", choices=("paper", "mpc"), default="paper",
                    help="the slow controller: 'paper' is the scenario's own nominal law, "
                         "'mpc' an obstacle-unaware IPOPT MPC (Scenario.make_mpc, "
                         "delayshield.systems.mpc) (default: paper)")
    rt.add_argument("--period", type=_positive_float, default=None, metavar="SECONDS",
                    help="sampling period T; the scenario is built with it, FUNCTION(T=SECONDS) "
                         "(default: the scenario's)")
    rt.add_argument("--steps", type=_positive_int, default=None, metavar="N",
                    help="sampling instants to run (default: the scenario's)")
    rt.add_argument("--clock", choices=("virtual", "real"), default="virtual",
                    help="'virtual': simulated time, deterministic, as fast as the computer "
                         "runs it (executor 'simulated'); 'real': wall-clock time, the loop "
                         "sleeps to each instant and the nominal runs in --executor "
                         "(default: virtual)")
    rt.add_argument("--compute-time", type=_compute_time, default=None, metavar="DIST",
                    help="simulated compute time of each nominal call, in seconds (virtual "
                         "clock only): fixed:S, uniform:LOW,HIGH, lognormal:MEDIAN,SIGMA, "
                         "pareto:MIN,SCALE,TAIL_INDEX, overrun:BASE,P,EXTRA or never "
                         "(default: the measured wall time of each call)")
    rt.add_argument("--fast-compute-time", type=_compute_time, default=None, metavar="DIST",
                    help="simulated compute time of each fast (shield) stage, same forms as "
                         "--compute-time (virtual clock only; default: its measured wall "
                         "time, so a loaded machine can cause overruns; give e.g. "
                         "fixed:0.0001 for a run that does not depend on this machine)")
    rt.add_argument("--shield-delay", type=_positive_int, default=1, metavar="K",
                    help="tau_s: the fast stage at instant k commits slot k + K; the guarantee "
                         "is for this delay (default: 1)")
    rt.add_argument("--nominal-delay", type=_nominal_delay, default="auto", metavar="K|auto",
                    help="tau_h: periods a nominal computation may take. 'auto' times the "
                         f"nominal on {_REALTIME_STATES} states (the scenario's x0 and the "
                         "states of a short run of its own nominal law, shielded at the "
                         "current state) and covers the "
                         f"{_REALTIME_QUANTILE:g} quantile of that latency (with "
                         f"--compute-time, of {_REALTIME_SAMPLES} samples of DIST) plus a "
                         f"slack of {100 * _REALTIME_SLACK:g} %% of the period, at least "
                         "1 ms, for the fast stages around the computation (default: auto)")
    rt.add_argument("--executor", choices=("thread", "process"), default=None,
                    help="where the nominal runs on the real clock: worker threads or "
                         "worker processes (spawn; the nominal must be picklable). Worker "
                         "threads enter the nominal one at a time and share the interpreter "
                         "lock with the fast stage, so prefer 'process' for the MPC "
                         "(default: process for mpc, thread for paper)")
    rt.add_argument("--mode", choices=("two_stage", "paper"), default="two_stage",
                    help="'two_stage': the runtime (slow nominal stage, fast certified stage); "
                         "'paper': the paper's single-stage controller for comparison, the "
                         "nominal inside the loop and the shield's delay tau = --shield-delay "
                         "(--nominal-delay and --workers do not apply) (default: two_stage)")
    rt.add_argument("--plan", action="store_true",
                    help="with --nominal mpc: the MPC proposes its whole plan (inputs for the "
                         "next --horizon slots), so slots that no fresher computation reaches "
                         "filter the plan's later entries instead of a held input")
    rt.add_argument("--workers", type=_positive_int, default=None, metavar="N",
                    help="concurrent nominal computations (default: tau_h, so that a "
                         "computation can start at every instant)")
    rt.add_argument("--backup-chain", type=_non_negative_int, default=1, metavar="N",
                    help="certified backups chained with each commit, for the N slots after "
                         "it; they are released when a later commit is late (default: 1)")
    rt.add_argument("--horizon", type=_positive_int, default=30, metavar="N",
                    help="prediction steps of the MPC (--nominal mpc; default: 30)")
    rt.add_argument("--seed", type=int, default=0, metavar="S",
                    help="seed of the simulated compute times (default: 0)")
    rt.add_argument("--json", action="store_true",
                    help="print summary.json on stdout instead of a text report")
    rt.add_argument("--no-progress", action="store_true",
                    help="hide the progress bar (shown on a terminal: standard error is a tty)")
    rt.add_argument("--out", required=True, type=_out_dir, metavar="DIR",
                    help="directory for summary.json, telemetry.csv, telemetry.json and "
                         "timeline.png")
    _add_force_option(rt)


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
                        "points, delay, workers, samples, run duration; see "
                        "delayshield.limits)")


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


def _aborted(exc: BaseException, out: str, header: str, as_json: bool) -> int:
    """Write what a two-run command computed before ``exc`` stopped it; its exit code."""
    from pathlib import Path

    runs = getattr(exc, "runs", None) or {}
    summary: dict[str, Any] = {mode: traj.summary() for mode, traj in runs.items()
                               if traj is not None}
    summary["aborted"] = {"mode": getattr(exc, "mode", None),
                          "error": f"{type(exc).__name__}: {exc}".splitlines()[0]}
    path = Path(out)
    path.mkdir(parents=True, exist_ok=True)
    (path / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if as_json:
        print(json.dumps(summary, indent=2))
    else:
        print(header)
        for mode, run in summary.items():
            if mode != "aborted":
                print(_report(mode, run))
        print(f"wrote {path / 'summary.json'} (the runs up to the exception)")
    interrupted = isinstance(exc, KeyboardInterrupt)
    print(f"delayshield: {'interrupted' if interrupted else 'error'}: the "
          f"{summary['aborted']['mode']} run stopped: {summary['aborted']['error']}",
          file=sys.stderr)
    return EXIT_INTERRUPTED if interrupted else EXIT_ABORTED


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from .experiments.scenario_run import reproduce, write_reproduction

    header = f"delayshield reproduce: tau={args.tau}, steps={args.steps}, T={args.T:g}"
    try:
        result = reproduce(steps=args.steps, tau=args.tau, T=args.T)
    except BaseException as exc:
        if getattr(exc, "runs", None) is None:
            raise
        return _aborted(exc, args.out, header, args.json)
    paths = write_reproduction(result, args.out, **_animation_kwargs(args))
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

    header = f"delayshield run {args.scenario}: tau={args.tau}, solver={args.solver}"
    try:
        result = run_scenario(args.scenario, args.tau, steps=args.steps, solver=args.solver,
                              margin=args.margin)
    except BaseException as exc:
        if getattr(exc, "runs", None) is None:
            raise
        return _aborted(exc, args.out, header, args.json)
    paths = write_scenario_run(result, args.out, **_animation_kwargs(args))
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

    options: dict[str, Any] = {}
    if args.scenario is not None:
        options["scenario"] = args.scenario
        for key in ("low", "high"):
            if getattr(args, key) is not None:
                options[key] = getattr(args, key)
    result = run_study(args.name, args.out, rollouts=args.rollouts, workers=args.workers,
                       scheduler=args.scheduler, resume=args.resume,
                       progress=not args.no_progress, **options)
    if args.json:
        print(json.dumps(strict_json({"study": result.name, "rows": result.rows}), indent=2))
    else:
        print(f"delayshield study {result.name}:")
        print(markdown_table(result.rows), end="")
        print("wrote " + ", ".join(str(p) for p in result.files.values()))
    return EXIT_OK


_CHECK_PAD = 0.1  # check's default box: widened by this fraction of its width (and absolute)


def _check_region(scenario: Any, filter_: Any) -> tuple[Any, Any]:
    """``check``'s default state box: the states of a short shielded nominal run, padded."""
    states = np.array(_latency_states(scenario, filter_, max(int(scenario.steps), 2)))
    states = states[np.all(np.isfinite(states), axis=1)]
    low, high = states.min(axis=0), states.max(axis=0)
    pad = np.maximum(_CHECK_PAD * (high - low), _CHECK_PAD)
    return low - pad, high + pad


def _cmd_check(args: argparse.Namespace) -> int:
    from .shield import Shield
    from .systems import resolve_scenario
    from .validity import check_barrier

    scenario = resolve_scenario(args.scenario)()
    system, barriers = scenario.system, list(scenario.barriers)
    x0 = np.asarray(scenario.x0, dtype=float).reshape(-1)
    problems: list[str] = []
    if x0.size != system.n_x:
        raise DelayShieldError(f"scenario {args.scenario}: x0 has {x0.size} entries, the "
                               f"system {system.n_x} states")
    x0_levels = {b.name: [float(v) for v in b.levels(x0)] for b in barriers}
    if not all(b.in_safe_set(x0) for b in barriers):
        problems.append("x0 is outside C_hat (some psi_j(x0) < 0)")
    try:
        u0 = np.asarray(scenario.nominal(x0), dtype=float).reshape(-1)
        if u0.size != system.n_u or not np.all(np.isfinite(u0)):
            problems.append(f"the nominal at x0 returned {u0.tolist()} (expected {system.n_u} "
                            "finite entries)")
    except Exception as exc:  # the user's nominal: report it, do not crash
        u0 = None
        problems.append(f"the nominal raised at x0: {type(exc).__name__}: {exc}")
    for key in ("low", "high"):
        value = getattr(args, key)
        if value is not None and len(value) != system.n_x:
            raise DelayShieldError(f"--{key}: expected {system.n_x} numbers for scenario "
                                   f"{args.scenario}, got {len(value)}")
    if args.low is None or args.high is None:
        default_low, default_high = _check_region(scenario, Shield(barriers).filter) \
            if u0 is not None else (x0 - _CHECK_PAD, x0 + _CHECK_PAD)
    low = np.asarray(args.low, dtype=float) if args.low is not None else default_low
    high = np.asarray(args.high, dtype=float) if args.high is not None else default_high
    if np.any(low > high):
        raise DelayShieldError("--low must be <= --high componentwise")
    inputs = None
    if args.input_low is not None or args.input_high is not None:
        if args.input_low is None or args.input_high is None:
            raise DelayShieldError("--input-low and --input-high go together")
        inputs = (np.asarray(args.input_low, dtype=float), np.asarray(args.input_high,
                                                                      dtype=float))
    elif not (np.all(np.isfinite(system.lower_bounds))
              and np.all(np.isfinite(system.upper_bounds))):
        raise DelayShieldError(
            f"scenario {args.scenario}: the system has unbounded inputs; give the inputs the "
            "shield may apply with --input-low and --input-high")
    result = check_barrier(system, barriers, (low, high), samples=args.samples, seed=args.seed,
                           margin=args.margin, T=scenario.T, input_region=inputs)
    if result.empty:
        problems.append(f"{result.empty} of {result.in_c_hat} sampled states of C_hat have no "
                        "permissive input")
    summary = {
        "scenario": args.scenario, "name": scenario.name, "n_x": system.n_x,
        "n_u": system.n_u, "T": scenario.T, "steps": scenario.steps,
        "barriers": [{"name": b.name, "relative_degree": b.relative_degree} for b in barriers],
        "x0": x0.tolist(), "x0_levels": x0_levels,
        "nominal_x0": u0.tolist() if u0 is not None else None,
        "region": {"low": low.tolist(), "high": high.tolist()},
        "samples": result.samples, "in_c_hat": result.in_c_hat, "empty": result.empty,
        "empty_fraction": result.empty_fraction, "method": result.method,
        "alpha_rates": [list(r) for r in result.alpha_rates],
        "worst_states": result.worst_states.tolist(), "worst_psi": result.worst_psi.tolist(),
        "warnings": list(result.warnings), "problems": problems, "ok": not problems,
    }
    if args.json:
        from .experiments.tables import strict_json

        print(json.dumps(strict_json(summary), indent=2))
    else:
        print(f"delayshield check {args.scenario}: {scenario.name}, n_x={system.n_x}, "
              f"n_u={system.n_u}, T={scenario.T}, steps={scenario.steps}")
        for b in barriers:
            levels = ", ".join(f"{v:+.3g}" for v in x0_levels[b.name])
            print(f"  barrier {b.name}: relative degree {b.relative_degree}, psi_j(x0) = "
                  f"({levels})")
        print("  nominal(x0) = " + (str([round(v, 6) for v in u0.tolist()]) if u0 is not None
                                    else "-"))
        box = ", ".join(f"[{lo:.3g}, {hi:.3g}]" for lo, hi in zip(low, high, strict=True))
        print(f"  permissive inputs: {result.empty} of {result.in_c_hat} states of C_hat "
              f"without one ({result.samples} samples of the box {box}, {result.method})")
        for note in result.warnings:
            print(f"  warning: {note}")
        for problem in problems:
            print(f"  problem: {problem}")
        print("scenario check passed: " + ("yes" if not problems else "NO"))
    return EXIT_OK if not problems else EXIT_UNSAFE


def _realtime_usage(args: argparse.Namespace) -> str | None:
    """The usage error of a ``realtime`` command line, if any (checked before any work)."""
    if args.clock == "real" and args.compute_time is not None:
        return ("--compute-time simulates compute times on the virtual clock; on the real "
                "clock they are measured (drop --compute-time or use --clock virtual)")
    if args.clock == "real" and args.fast_compute_time is not None:
        return ("--fast-compute-time simulates the fast stage on the virtual clock; on the "
                "real clock it is measured (drop it or use --clock virtual)")
    if args.plan and args.nominal != "mpc":
        return "--plan is for --nominal mpc (the MPC's whole plan as proposals)"
    if args.clock == "virtual" and args.executor is not None:
        return "--executor is for --clock real (the virtual clock simulates the nominal stage)"
    if (args.nominal_delay == "auto" and args.compute_time is not None
            and not math.isfinite(_sampled_quantile(args.compute_time, args.seed))):
        return (f"--nominal-delay auto: the {_REALTIME_QUANTILE:g} quantile of --compute-time "
                "is infinite (a nominal that never answers); give --nominal-delay K")
    return None


def _realtime_slack(period: float) -> float:
    """Seconds added to the latency quantile for ``--nominal-delay auto``: the computation
    starts after its instant's fast stage and must arrive before its slot's."""
    return max(1e-3, _REALTIME_SLACK * period)


def _sampled_quantile(compute_time: Any, seed: int) -> float:
    rng = np.random.default_rng(seed)
    samples = np.array([compute_time.sample(rng) for _ in range(_REALTIME_SAMPLES)])
    return float(np.quantile(samples, _REALTIME_QUANTILE)) if np.all(np.isfinite(samples)) \
        else math.inf


def _latency_states(scenario: Any, filter_: Any, count: int) -> list[Any]:
    """``x0`` and the states of a short model run of the scenario's own nominal, shielded at
    the current state (stops early when the shield has no permissive input)."""
    from .errors import ShieldInfeasible

    x = np.asarray(scenario.x0, dtype=float)
    states = [x]
    while len(states) < count:
        try:
            u = filter_(x, np.asarray(scenario.nominal(x), dtype=float).reshape(-1)).u
        except ShieldInfeasible:
            break
        x = scenario.system.step(x, u)
        if not np.all(np.isfinite(x)):
            break
        states.append(x)
    return states


def _latency_note(profile: Any, tel: Any, executor: str) -> str:
    """Why the pre-run profile (which sized tau_h) and the in-run latencies differ."""
    started = np.asarray(tel.nominal_started, dtype=float)
    took = np.asarray(tel.nominal_finished, dtype=float) - started
    took = took[np.isfinite(took)]
    if took.size == 0:
        return ""
    first = took[:profile.n]
    return (
        f"latency: the two figures time different calls. nominal_profile (p50 "
        f"{_ms(profile.p50)} ms) timed {profile.n} calls before the run, in this process, on "
        f"x0 and the next {profile.n - 1} states of a model run of the scenario's own nominal: "
        "the start, where the nominal corrects the initial state (an MPC needs the most "
        "iterations there, and its warm start follows a path it did not steer), with the "
        "start-up of a fresh solver in the first calls; the in-run latency (p50 "
        f"{_ms(float(np.median(took)))} ms) covers all {took.size} finished computations of "
        f"this run ({executor} executor), most of them later, where the warm-started solver "
        f"converges in a few iterations; its first {first.size} computations had p50 "
        f"{_ms(float(np.median(first)))} ms. tau_h is sized on the profile: on the safe side")


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value * 1e3:.3g}"


def _cmd_realtime(args: argparse.Namespace) -> int:
    import pickle
    from pathlib import Path

    from .errors import DegradedRunWarning, ShieldInfeasible
    from .native import build_or_fall_back
    from .plotting import plot_timeline
    from .runtime import Runtime, RuntimeConfig, SimulatedPlant
    from .runtime.latency import LatencyProfile, measure_latency, suggest_delay
    from .shield import Shield
    from .systems import resolve_scenario

    factory = resolve_scenario(args.scenario)
    if args.period is not None:
        scenario = factory(T=args.period)
        period = float(args.period)
    else:
        scenario = factory()
        period = float(scenario.T if scenario.T is not None else 0.05)
    if args.nominal == "mpc" and scenario.make_mpc is None:
        print(f"delayshield realtime: error: --nominal mpc: the scenario {args.scenario} has "
              "no MPC (Scenario.make_mpc is None); use --nominal paper", file=sys.stderr)
        return EXIT_USAGE
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)  # before the run: an unwritable DIR fails at once
    steps = args.steps if args.steps is not None else scenario.steps
    virtual = args.clock == "virtual"
    executor: Literal["simulated", "thread", "process"] = "simulated" if virtual else (
        args.executor or ("process" if args.nominal == "mpc" else "thread"))

    def make_nominal() -> Any:
        if args.nominal == "paper":
            return scenario.nominal
        assert scenario.make_mpc is not None
        mpc: Any = scenario.make_mpc(args.horizon)
        return mpc.plan if args.plan else mpc

    nominal = make_nominal()
    if executor == "process":
        try:
            pickle.dumps(nominal)
        except Exception as exc:
            print(f"delayshield realtime: error: the {args.nominal} nominal of "
                  f"{args.scenario} cannot be sent to a worker process ({type(exc).__name__}: "
                  f"{exc}); use --executor thread", file=sys.stderr)
            return EXIT_USAGE

    shield = Shield(list(scenario.barriers))
    compiled = build_or_fall_back(shield.compile, False)
    filter_ = compiled.filter if compiled is not None else shield.filter

    profile = None
    show_progress = not args.no_progress and not args.json and sys.stderr.isatty()
    if args.nominal_delay != "auto":
        tau_h, basis = int(args.nominal_delay), "given"
    elif args.compute_time is not None:
        rng = np.random.default_rng(args.seed)
        sampled = LatencyProfile.from_samples(
            [args.compute_time.sample(rng) for _ in range(_REALTIME_SAMPLES)])
        slack = _realtime_slack(period)
        tau_h = suggest_delay(sampled, period, _REALTIME_QUANTILE, margin=slack)
        basis = (f"auto: {_REALTIME_QUANTILE:g} quantile of {_REALTIME_SAMPLES} samples of "
                 f"--compute-time + {_ms(slack)} ms slack")
        if not args.json:
            print(f"compute time ({_REALTIME_SAMPLES} samples): p50 {_ms(sampled.p50)} ms, "
                  f"p99 {_ms(sampled.p99)} ms, max {_ms(sampled.max)} ms")
    else:
        if show_progress:
            print(f"measuring the {args.nominal} nominal's latency on {_REALTIME_STATES} "
                  "states ...", file=sys.stderr, flush=True)
        states = _latency_states(scenario, filter_, _REALTIME_STATES)
        profile = measure_latency(make_nominal(), states, repeats=1, warmup=1)
        slack = _realtime_slack(period)
        tau_h = suggest_delay(profile, period, _REALTIME_QUANTILE, margin=slack)
        basis = (f"auto: {_REALTIME_QUANTILE:g} quantile of the latency measured on "
                 f"{profile.n} states + {_ms(slack)} ms slack")
        if not args.json:
            print(f"nominal latency ({args.nominal}, {profile.n} calls on x0 and a shielded run "
                  f"of the scenario's nominal): p50 {_ms(profile.p50)} ms, p90 "
                  f"{_ms(profile.p90)} ms, p99 {_ms(profile.p99)} ms, p99.9 "
                  f"{_ms(profile.p999)} ms, max {_ms(profile.max)} ms"
                  + (f", {profile.errors} calls raised" if profile.errors else ""))
    paper = args.mode == "paper"
    if paper:
        tau_h, basis = args.shield_delay, "paper mode: the nominal runs inside the loop"
    if not args.json:
        print(f"tau_h = {tau_h} ({basis}; T = {period:g} s), tau_s = {args.shield_delay}")

    if paper:
        config = RuntimeConfig.paper(
            period, args.shield_delay, backup_chain=args.backup_chain, executor="simulated"
            if virtual else "thread", nominal_compute_time=args.compute_time,
            fast_compute_time=args.fast_compute_time, seed=args.seed)
    else:
        config = RuntimeConfig(
            period=period, shield_delay=args.shield_delay, nominal_delay=tau_h,
            backup_chain=args.backup_chain, executor=executor,
            workers=args.workers if args.workers is not None else tau_h,
            nominal_compute_time=args.compute_time,
            fast_compute_time=args.fast_compute_time, seed=args.seed)
    runtime = Runtime(scenario.system, scenario.barriers, nominal, config,
                      shield=compiled if compiled is not None else shield,
                      backend="auto" if compiled is not None else "python")
    # the scenario's task is defined for its own horizon: judged on runs at least that long
    judged = scenario.task_met is not None and steps >= int(scenario.steps)
    stopped: BaseException | None = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DegradedRunWarning)  # the verdict is printed below
        try:
            tel = runtime.run(SimulatedPlant(scenario.plant_system, scenario.x0,
                                             seed=args.seed), steps,
                              task=scenario.task_met if judged else None,
                              progress=show_progress)
        except BaseException as exc:  # the run up to that instant is kept and written
            if getattr(exc, "telemetry", None) is None:
                raise
            stopped, tel = exc, exc.telemetry  # type: ignore[attr-defined]
    infeasible = stopped if isinstance(stopped, ShieldInfeasible) else None
    verdict = tel.verdict()

    summary = tel.summary()
    summary.update(
        scenario=args.scenario, nominal=args.nominal,
        horizon=args.horizon if args.nominal == "mpc" else None,
        nominal_profile=profile.to_dict() if profile is not None else None,
        latency_note=_latency_note(profile, tel, executor) if profile is not None else None,
        nominal_delay_basis=basis, clock=args.clock, plan=bool(args.plan),
        infeasible=str(infeasible).splitlines()[0] if infeasible is not None else None,
        task_judged=judged if scenario.task_met is not None else None,
        compute_time=repr(args.compute_time) if args.compute_time is not None else None)
    paths = {"summary": out / "summary.json", "telemetry_csv": out / "telemetry.csv",
             "telemetry_json": out / "telemetry.json", "timeline": out / "timeline.png"}
    paths["summary"].write_text(json.dumps(summary, indent=2) + "\n")
    tel.to_csv(paths["telemetry_csv"])
    tel.to_json(paths["telemetry_json"])
    plot_timeline(tel, paths["timeline"],
                  title=f"{args.scenario}, {args.nominal} nominal, {args.clock} clock "
                        f"({executor}): tau_s = {tel.tau_s}, tau_h = {tel.tau_h}, "
                        f"T = {period:g} s")
    ok = (bool(summary["safe"]) and summary["uncertified_steps"] == 0
          and infeasible is None)
    if isinstance(stopped, KeyboardInterrupt):
        code = EXIT_INTERRUPTED
    elif not ok:
        code = EXIT_UNSAFE
    elif stopped is not None:
        code = EXIT_ABORTED
    elif verdict.degraded:
        code = EXIT_DEGRADED
    elif verdict.task_met is False:
        code = EXIT_TASK_NOT_MET
    else:
        code = EXIT_OK
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        nl, sl = summary["nominal_latency"], summary["shield_latency"]
        miss_rate = 100.0 * summary["deadline_miss_rate"]
        print(f"delayshield realtime {args.scenario}: nominal={args.nominal}, clock={args.clock} "
              f"({executor}), T={period:g} s, tau_s={tel.tau_s}, tau_h={tel.tau_h}, "
              f"{summary['steps']} steps")
        print(f"  safe={'yes' if summary['safe'] else 'NO'} min_h={summary['min_h']:+.3e} "
              f"uncertified_steps={summary['uncertified_steps']} "
              f"shield_active_steps={summary['shield_active_steps']}")
        print(f"  nominal: {summary['nominal_computations']} computations, "
              f"deadline_misses={summary['deadline_misses']} ({miss_rate:.1f}%), "
              f"failures={summary['nominal_failures']}, latency p50/p99/max = "
              f"{_ms(nl['p50'])}/{_ms(nl['p99'])}/{_ms(nl['max'])} ms"
              + (f", warm-up {summary['warmup_time']:.3g} s" if summary["warmup_time"]
                 else ""))
        print(f"  fast stage: latency p50/p99/max = {_ms(sl['p50'])}/{_ms(sl['p99'])}/"
              f"{_ms(sl['max'])} ms, overruns={summary['fast_overruns']}, "
              f"fallback_steps={summary['fallback_steps']}, "
              f"backup_releases={summary['backup_releases']}, "
              f"held_releases={summary['held_releases']}, "
              f"max_lateness={_ms(summary['max_lateness'])} ms")
        if summary["latency_note"]:
            print("  " + summary["latency_note"])
        print("wrote " + ", ".join(str(p) for p in paths.values()))
        if stopped is not None:
            print(f"  stopped at step {tel.steps} ({tel.stop_reason}): "
                  f"{tel.stop_message or type(stopped).__name__}")
        task = ("-" if scenario.task_met is None else
                "not judged (the run is shorter than the scenario's "
                f"{int(scenario.steps)} steps)" if not judged else
                "yes" if verdict.task_met else "NO")
        print(f"  verdict: {verdict.label} (degraded: {'yes' if verdict.degraded else 'no'}, "
              f"task met: {task})")
        for reason in verdict.reasons:
            print(f"  warning: {reason}")
        for note in tel.notes:
            print(f"  note: {note}")
        print("safe and certified: " + ("yes" if ok else "NO"))
    if verdict.degraded or code != EXIT_OK:
        print(f"delayshield realtime: warning: verdict {verdict.label}"
              + (": " + "; ".join(verdict.reasons) if verdict.reasons else "")
              + f" (exit code {code})", file=sys.stderr)
    return code

# --------------------------------------------------------------------------- ros2
def _add_ros2_parser(sub: Any, scenarios: list[str]) -> None:
    r2 = sub.add_parser(
        "ros2",
        help="run a scenario over ROS 2: a simulated robot, its MPC and the shield node "
             "(extra ros2)",
        description=(
            "Start three ROS 2 nodes on the local host only (ROS_AUTOMATIC_DISCOVERY_RANGE="
            "LOCALHOST, a ROS domain of its own), each in its own process: a simulated robot "
            "(the scenario's plant, with --mismatch), a nominal planner (the scenario's MPC, "
            "or its nominal law) and delayshield.ros2.ShieldNode between them, which commits "
            "certified commands to slots, releases one per period and publishes diagnostics. "
            "Writes summary.json (the fields of 'delayshield realtime' on the robot's true "
            "states, plus the messages published, received and dropped per topic and the "
            "state age at the instants), telemetry.csv, telemetry.json, timeline.png, the "
            "three nodes' records and logs to --out. Needs pip install 'delayshield[ros2]'. "
            + _SCENARIO_FORMS + "."
        ),
        epilog=("exit code 0 when the robot stayed safe and every released command was "
                "certified, 1 otherwise, 2 on a usage error, 3 when the library refused the "
                "configuration (including a missing ros2 extra or a node that failed; its log "
                "is in DIR/logs), 4 when an output cannot be written"),
    )
    r2.add_argument("scenario", type=_scenario_spec, metavar="SCENARIO",
                    help=_scenario_help(scenarios))
    r2.add_argument("--duration", type=_positive_float, default=10.0, metavar="S",
                    help="seconds of shield instants (default: 10)")
    r2.add_argument("--out", required=True, type=_out_dir, metavar="DIR",
                    help="directory for summary.json, the telemetry, timeline.png and the "
                         "nodes' records and logs")
    r2.add_argument("--period", type=_positive_float, default=None, metavar="SECONDS",
                    help="sampling period T (default: the scenario's)")
    r2.add_argument("--shield-delay", type=_positive_int, default=1, metavar="K",
                    help="tau_s: the instant k commits slot k + K (default: 1)")
    r2.add_argument("--backup-chain", type=_non_negative_int, default=1, metavar="N",
                    help="certified backups chained with each commit (default: 1)")
    r2.add_argument("--nominal", choices=("mpc", "paper"), default="mpc",
                    help="the planner node: the scenario's MPC proposing whole plans, or its "
                         "nominal law (default: mpc)")
    r2.add_argument("--horizon", type=_positive_int, default=30, metavar="N",
                    help="MPC prediction steps (default: 30)")
    r2.add_argument("--mismatch", type=_positive_float, default=1.0, metavar="FACTOR",
                    help="the robot's plant-parameter factor (the scenario's mismatch; "
                         "default: 1, the model itself)")
    r2.add_argument("--state-map", default=None, metavar="FIELDS",
                    help="send the state as nav_msgs/Odometry with this declared map, one "
                         "field per state component, e.g. position.x,position.y,"
                         "orientation.yaw for the unicycle (default: a stamped "
                         "Float64MultiArray)")
    r2.add_argument("--input-map", default=None, metavar="FIELDS",
                    help="send the commands as geometry_msgs/TwistStamped with this map, e.g. "
                         "angular.z for the unicycle (default: Float64MultiArray)")
    r2.add_argument("--domain-id", type=_non_negative_int, default=None, metavar="N",
                    help="ROS_DOMAIN_ID of the run (default: one drawn in 1..100)")
    r2.add_argument("--json", action="store_true",
                    help="print summary.json on stdout instead of a text report")


def _cmd_ros2(args: argparse.Namespace) -> int:
    from .ros2.demo import DemoConfig, run_demo

    config = DemoConfig(scenario=args.scenario, duration=args.duration, period=args.period,
                        shield_delay=args.shield_delay, backup_chain=args.backup_chain,
                        mismatch=args.mismatch, nominal=args.nominal, horizon=args.horizon,
                        state_map=args.state_map, input_map=args.input_map,
                        domain_id=args.domain_id)
    summary = run_demo(config, args.out)
    ok = bool(summary["safe"]) and summary["uncertified_steps"] == 0 and summary["steps"] > 0
    if args.json:
        print(json.dumps(summary, indent=2))
        return EXIT_OK if ok else EXIT_UNSAFE
    ages, msgs = summary["state_age"], summary["messages"]
    print(f"delayshield ros2 {args.scenario}: {summary['steps']} instants at T = "
          f"{summary['period']:g} s, tau_s = {summary['tau_s']}, domain {summary['domain_id']}, "
          f"backend {summary['backend']}")
    print(f"  safe={'yes' if summary['safe'] else 'NO'} min_h={summary['min_h']:+.3e} "
          f"uncertified_steps={summary['uncertified_steps']} "
          f"uncertified_commits={summary['uncertified_commits']} "
          f"shield_active_steps={summary['shield_active_steps']} "
          f"fallback_steps={summary['fallback_steps']} "
          f"backup_releases={summary['backup_releases']} "
          f"held_releases={summary['held_releases']}")
    print(f"  state age p50/p99 = {_ms(ages['p50'])}/{_ms(ages['p99'])} ms; fast stage "
          f"p50/p99 = {_ms(summary['shield_latency']['p50'])}/"
          f"{_ms(summary['shield_latency']['p99'])} ms; nominal p50/p99 = "
          f"{_ms(summary['nominal_latency']['p50'])}/{_ms(summary['nominal_latency']['p99'])} "
          "ms")
    print("  messages (published/received/dropped): " + ", ".join(
        f"{topic} {m['published']}/{m['received']}/{m.get('dropped', m.get('skipped', 0))}"
        for topic, m in msgs.items()))
    print(f"wrote {args.out}/summary.json, telemetry.csv, telemetry.json, timeline.png")
    print("safe and certified: " + ("yes" if ok else "NO"))
    return EXIT_OK if ok else EXIT_UNSAFE



def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``delayshield`` console script; returns the exit code."""
    parser = _build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "animate_frames", None) is not None and not args.animate:
        parser.error("--animate-frames needs --animate")
    if args.command == "realtime" and (problem := _realtime_usage(args)) is not None:
        parser.error(problem)
    if args.command == "study" and args.scenario is not None:
        from .experiments.studies import SCENARIO_STUDIES, scenario_refusal

        if args.name not in SCENARIO_STUDIES:
            parser.error(scenario_refusal(args.name))
    if (args.command == "study" and args.scenario is None
            and (args.low is not None or args.high is not None)):
        parser.error("--low and --high are for --scenario (the shipped studies fix their "
                     "initial states)")
    commands = {"reproduce": _cmd_reproduce, "run": _cmd_run, "sweep": _cmd_sweep,
                "study": _cmd_study, "check": _cmd_check, "realtime": _cmd_realtime,
                "ros2": _cmd_ros2}
    if args.command not in commands:  # pragma: no cover - argparse checks the choices
        parser.error(f"unknown command {args.command!r}")
    try:
        with allow_large() if getattr(args, "force", False) else contextlib.nullcontext():
            return commands[args.command](args)
    except ScenarioFileNotFoundError as exc:  # a DelayShieldError and an OSError
        print(f"delayshield: error: {exc}", file=sys.stderr)
        return EXIT_IO
    except DelayShieldError as exc:
        print(f"delayshield: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except OSError as exc:
        print(f"delayshield: error: {exc}", file=sys.stderr)
        return EXIT_IO
    except KeyboardInterrupt:
        print("delayshield: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except MemoryError:
        print("delayshield: error: not enough memory for this request (MemoryError); lower "
              "the sizes asked for (--steps, the sweep's grid, ...)", file=sys.stderr)
        return EXIT_ERROR
    except Exception as exc:  # user code (a scenario's nominal, a plant) or a bug: one line
        where = traceback.extract_tb(exc.__traceback__)[-1]
        print(f"delayshield: error: the command was aborted by {type(exc).__name__}: {exc} "
              f"(raised at {where.filename}:{where.lineno})", file=sys.stderr)
        return EXIT_ABORTED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
