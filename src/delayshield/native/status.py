"""Status codes of the native runtime: one table for C and Python.

:class:`Status` is the table: each member carries its integer value and its meaning.
:func:`c_header` generates ``ds_status.h`` (the C enum ``ds_status``) from it, so the C code
and the Python callers can never disagree; the header is part of every build's sources and
its hash is in the library's signature (:func:`delayshield.native.sources.signature_text`).

Codes 0-6 are answers of ``ds_filter`` / ``ds_step`` / ``ds_reset``; codes from 7 on are
errors of the capsule (its memory) or of a generated function, never an answer.
"""

from __future__ import annotations

import enum
import hashlib

__all__ = ["Status", "c_header", "describe", "table_hash"]


class Status(enum.IntEnum):
    """What a native call did (``ds_status`` in C: ``DS_`` + the member's name).

    Certified (``PASS`` or ``MODIFIED``) means ``min_i psi_r^i >= margin`` (pass-through)
    or ``>= margin - tol`` (a refined root), NaN never certifying, the input inside the
    bounds.
    """

    meaning: str

    def __new__(cls, value: int, meaning: str) -> Status:
        obj = int.__new__(cls, value)
        obj._value_ = value
        obj.meaning = meaning
        return obj

    PASS = 0, "u_H permissive, passed through (ds_reset: every initial input certified)"
    MODIFIED = 1, "u_H replaced by the nearest permissive input (certified)"
    FALLBACK = 2, "u_H not permissive and no native solver for this problem: the caller solves"
    INFEASIBLE = 3, "no permissive input found; out holds the input with the largest psi found"
    BAD_NOMINAL = 4, "the nominal input is not finite"
    BAD_STATE = 5, "the state (measured or predicted) is not finite"
    NOT_IN_SAFE_SET = 6, "ds_reset: the initial state is not in C_hat"
    NO_MEMORY = 7, "the capsule could not be allocated"
    NO_SLOT = 8, ("a generated function has no free memory slot (more capsules alive than "
                  "CASADI_MAX_NUM_THREADS)")
    EVAL_FAILED = 9, "a generated function reported an error"
    BAD_ARGUMENT = 10, "a null or uninitialised capsule, or an unknown function index"

    @property
    def certified(self) -> bool:
        """``PASS`` or ``MODIFIED``."""
        return self <= Status.MODIFIED

    @property
    def is_error(self) -> bool:
        """A capsule or evaluation error (not an answer of the shield)."""
        return self >= Status.NO_MEMORY


def describe(code: int) -> str:
    """``"NAME (meaning)"`` of a status code (also for a code outside the table)."""
    member = Status._value2member_map_.get(int(code))
    if not isinstance(member, Status):
        return f"unknown status {int(code)}"
    return f"{member.name} ({member.meaning})"


def c_header() -> str:
    """``ds_status.h``: the enum ``ds_status`` generated from :class:`Status`."""
    width = max(len(s.name) for s in Status) + 3
    lines = [
        "/* delayshield: status codes of the native runtime (generated from",
        " * delayshield/native/status.py; do not edit) */",
        "#ifndef DS_STATUS_H", "#define DS_STATUS_H", "", "typedef enum ds_status {",
    ]
    for s in Status:
        lines.append(f"    {('DS_' + s.name):<{width}} = {int(s)},  /* {s.meaning} */")
    lines += ["} ds_status;", "",
              "/* success of ds_init, ds_create, ds_call and the batched calls */",
              "#define DS_OK DS_PASS", f"#define DS_STATUS_COUNT {len(Status)}", "",
              "#endif", ""]
    return "\n".join(lines)


def table_hash() -> str:
    """First 12 hex digits of the SHA-256 of :func:`c_header` (in the signature)."""
    return hashlib.sha256(c_header().encode()).hexdigest()[:12]
