"""The fast stage's native records and settings: one table for C and Python.

A step record, a release record and a loop record are flat arrays of doubles; the tables
here name their fields. :func:`config_header` generates ``ds_fast_config.h`` (field offsets
``DS_REC_*``, ``DS_REL_*``, ``DS_LOOP_*``, the source codes and the stage's settings) from
them, and the Python callers read records through :func:`layout`'s named slices, so C and
Python can never disagree about a position.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from ..errors import InvalidInputError

__all__ = ["IO", "LOOP_RECORD", "POLICIES", "PROPOSAL_SOURCES", "RECORD", "RELEASE",
           "RELEASE_SOURCES", "FastSpec", "config_header", "layout", "size"]

PROPOSAL_SOURCES: tuple[str, ...] = ("fresh", "plan", "held", "backup_policy", "inline",
                                     "stale_state")
"""Where a commit's filtered proposal came from; the index is its code (``DS_SRC_*``).
``stale_state``: the native loop made no commit (the measured state was older than one
period at the deadline)."""
RELEASE_SOURCES: tuple[str, ...] = ("initial", "committed", "backup", "held")
"""What a slot released; the index is its code (``DS_REL_INITIAL`` ...)."""
POLICIES: tuple[str, ...] = ("none", "fallback", "nominal")
"""The role of the policy compiled into a fast stage (``DS_FAST_POLICY_*``): none (hold the
last proposal), the backup policy of the two-stage runtime, or the paper mode's nominal."""

Field = tuple[str, int | str]
RECORD: tuple[Field, ...] = (
    ("instant", 1), ("slot", 1), ("source", 1), ("age", 1), ("status", 1), ("accepted", 1),
    ("certified", 1), ("modified", 1), ("chain", 1), ("psi", 1), ("at", 1), ("duration", 1),
    ("latency", 1), ("chain_latency", 1), ("x_predicted", "nx"), ("u_nominal", "nu"),
    ("u", "nu"))
"""A step record (``ds_fast_step``): the commit of slot ``slot`` at instant ``instant``."""
RELEASE: tuple[Field, ...] = (("slot", 1), ("source", 1), ("certified", 1), ("u", "nu"))
"""A release record (``ds_fast_release``)."""
IO: tuple[Field, ...] = (("k", 1), ("now", 1), ("duration", 1), ("extra", 1), ("offers", 1),
                         ("inbox", 1), ("certified", 1), ("x", "nx"), ("u", "nu"))
"""The arguments of the bound calls (``ds_fast_*_io``), for callers that pay per argument
(Python's ctypes: about 0.3 us each). ``offers``: entries staged in the inbox (each
``slot, start, rows`` and ``rows x n_u`` inputs), handed over in order by the next bound
call; ``inbox``: the inbox's capacity in doubles; ``u``, ``certified``: the input
``ds_fast_commit_io`` commits."""
LOOP_RECORD: tuple[Field, ...] = (
    ("flags", 1), ("lateness", 1), ("state_age", 1), ("step_status", 1), ("state", "nx"),
    ("planned", "plan"))
"""The loop's part of a ring entry (followed by a release and a step record); ``flags``:
bit 0 the state was fresh and the step ran, bit 1 the state was stale (older than one
period at the deadline, or none yet): no commit, bit 2 the loop stopped after this
instant; ``planned``: the inputs slots ``k + tau_s .. k + tau_s + loop_plan - 1`` will
release as things stand after the step (for the caller's slow stage)."""


def size(fields: tuple[Field, ...], n_x: int, n_u: int, plan: int = 0) -> int:
    """Doubles in a record of ``fields`` (``plan``: the loop's planned inputs)."""
    dims = {"nx": n_x, "nu": n_u, "plan": n_u * plan}
    return sum(dims[s] if isinstance(s, str) else s for _, s in fields)


def layout(fields: tuple[Field, ...], n_x: int, n_u: int, start: int = 0,
           plan: int = 0) -> dict[str, slice]:
    """Named slices of a record of ``fields`` starting at ``start``."""
    dims = {"nx": n_x, "nu": n_u, "plan": n_u * plan}
    out, at = {}, start
    for name, s in fields:
        n = dims[s] if isinstance(s, str) else s
        out[name] = slice(at, at + n)
        at += n
    return out


@dataclass(frozen=True, kw_only=True)
class FastSpec:
    """The fast stage compiled into a step's library (with the step's predictor over
    ``horizon = tau_s`` and the step's ``nominal`` as its policy).

    Attributes
    ----------
    backup_chain : int
        Certified backups chained after each commit.
    policy : {"none", "fallback", "nominal"}
        The role of the step's ``nominal`` function (``"none"``: it has none).
    on_infeasible : {"raise", "best_effort"}
        ``"raise"``: a commit without a permissive input is not made (the call says so);
        ``"best_effort"``: the best input is committed, flagged uncertified.
    plan_slots : int
        Proposal table entries (slots ahead of the next commit a proposal may be for).
    on_bad_policy : {"hold", "raise"}
        Paper mode, when the compiled nominal is not finite: ``"hold"`` filters the proposal
        held (the runtime's paper mode); ``"raise"`` commits nothing and says so
        (``DS_BAD_NOMINAL``: :class:`~delayshield.controller.SafeController` raises).
    loop : bool
        Compile the native real-time loop (``ds_loop.c``, POSIX threads) as well.
    loop_ring : int
        Entries of the loop's record ring (a power of two).
    loop_inbox : int
        Entries of the loop's proposal inbox (a power of two).
    loop_plan : int
        Planned inputs in each loop record (the slow stage needs ``tau_h``).
    """

    backup_chain: int
    policy: Literal["none", "fallback", "nominal"] = "none"
    on_infeasible: Literal["raise", "best_effort"] = "raise"
    plan_slots: int = 256
    on_bad_policy: Literal["hold", "raise"] = "hold"
    loop: bool = False
    loop_ring: int = 4096
    loop_inbox: int = 256
    loop_plan: int = 1

    def __post_init__(self) -> None:
        if self.policy not in POLICIES:
            raise InvalidInputError(f"FastSpec.policy must be one of {POLICIES}, got "
                                    f"{self.policy!r}")
        if self.on_bad_policy not in ("hold", "raise"):
            raise InvalidInputError(f"FastSpec.on_bad_policy must be hold or raise, got "
                                    f"{self.on_bad_policy!r}")
        if self.on_infeasible not in ("raise", "best_effort"):
            raise InvalidInputError(f"FastSpec.on_infeasible must be raise or best_effort, "
                                    f"got {self.on_infeasible!r}")
        for name in ("backup_chain", "plan_slots", "loop_ring", "loop_inbox", "loop_plan"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name ==
                                                                      "backup_chain" else 1):
                raise InvalidInputError(f"FastSpec.{name} must be a non-negative integer, "
                                        f"got {v!r}")
        for name in ("loop_ring", "loop_inbox"):
            v = getattr(self, name)
            if v & (v - 1):
                raise InvalidInputError(f"FastSpec.{name} must be a power of two, got {v}")

    @property
    def label(self) -> str:
        return (f"fast:L={self.backup_chain},policy={self.policy},"
                f"infeasible={self.on_infeasible}"
                f"{',bad_policy=raise' if self.on_bad_policy == 'raise' else ''}"
                f"{f',loop(plan={self.loop_plan})' if self.loop else ''}")


def _defines(prefix: str, fields: tuple[Field, ...], n_x: int, n_u: int,
             plan: int = 0) -> list[str]:
    lay = layout(fields, n_x, n_u, plan=plan)
    return [f"#define {prefix}{name.upper()} {sl.start}" for name, sl in lay.items()] + [
        f"#define {prefix}SIZE {size(fields, n_x, n_u, plan)}"]


def config_header(spec: FastSpec, n_x: int, n_u: int, tau_s: int) -> str:
    """``ds_fast_config.h``: the fast stage's settings, record layouts and codes (``tau_s``:
    the slots between an instant and the slot it commits)."""
    ring = 1
    while ring < tau_s + spec.backup_chain + 2:
        ring *= 2
    loop_len = size(LOOP_RECORD, n_x, n_u, spec.loop_plan)
    rel_len = size(RELEASE, n_x, n_u)
    return "\n".join([
        "/* delayshield: the fast stage's settings and record layouts (generated from",
        " * delayshield/native/fast_layout.py; do not edit) */",
        "#ifndef DS_FAST_CONFIG_H", "#define DS_FAST_CONFIG_H",
        f"#define DS_FAST_TAU {tau_s}", f"#define DS_FAST_BACKUPS {spec.backup_chain}",
        f"#define DS_FAST_RING {ring}", f"#define DS_FAST_PLAN {spec.plan_slots}",
        *(f"#define DS_FAST_POLICY_{p.upper()} {k}" for k, p in enumerate(POLICIES)),
        f"#define DS_FAST_POLICY DS_FAST_POLICY_{spec.policy.upper()}",
        f"#define DS_FAST_RAISE {int(spec.on_infeasible == 'raise')}",
        f"#define DS_FAST_POLICY_RAISE {int(spec.on_bad_policy == 'raise')}",
        f"#define DS_LOOP_RING_SIZE {spec.loop_ring}",
        f"#define DS_LOOP_INBOX_SIZE {spec.loop_inbox}",
        *(f"#define DS_SRC_{s.upper()} {k}" for k, s in enumerate(PROPOSAL_SOURCES)),
        *(f"#define DS_REL_{s.upper()} {k}" for k, s in enumerate(RELEASE_SOURCES)),
        "/* a step record (ds_fast_step) */", *_defines("DS_REC_", RECORD, n_x, n_u),
        "/* a release record (ds_fast_release) */", *_defines("DS_REL_", RELEASE, n_x, n_u),
        "/* the arguments of the bound calls (ds_fast_*_io) */", *_defines("DS_IO_", IO, n_x, n_u),
        "/* a loop ring entry: the loop's fields, then a release and a step record */",
        f"#define DS_LOOP_PLAN {spec.loop_plan}",
        *_defines("DS_LOOP_", LOOP_RECORD, n_x, n_u, plan=spec.loop_plan),
        f"#define DS_LOOP_RELEASE {loop_len}",
        f"#define DS_LOOP_STEP {loop_len + rel_len}",
        f"#define DS_LOOP_ENTRY {loop_len + rel_len + size(RECORD, n_x, n_u)}",
        "#endif", ""])
