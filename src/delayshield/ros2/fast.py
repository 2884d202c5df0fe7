"""The fast stage the shield node drives: ``reset(x0)``, ``release(k)``, ``step(k, x, proposal)``.

One sampling instant of :class:`~delayshield.runtime.Runtime`'s fast stage as an object a
ROS timer callback can call: it owns the actuator buffer (every input committed to a slot,
released in that slot, nothing applied on arrival), the predictor over the inputs committed
to slots ``k .. k + tau_s - 1`` (eq. 18), the filter (eqs. 20-21) and the chain of certified
backups (Step 2's construction).

This module is the thin adapter the node is written against until the runtime exports the
same object; it is built from the runtime's public parts (:class:`ActuatorBuffer`,
:class:`~delayshield.delay.Predictor`, :func:`~delayshield.controller.initial_inputs`, the
compiled filter) with the runtime's semantics, and is replaced by the runtime's own fast
stage when that lands.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .._fast import FastFunction
from .._tracing import as_nominal_output, as_vector
from ..barrier import HighOrderCBF
from ..controller import initial_inputs
from ..delay import Predictor
from ..errors import InvalidInputError, ShieldInfeasible
from ..runtime.actuator import ActuatorBuffer, Release
from ..shield import CompiledFilter, Shield, ShieldResult
from ..system import DiscreteSystem

__all__ = ["Commit", "FastStage"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Commit:
    """What the fast stage committed at one sampling instant.

    Attributes
    ----------
    instant : int
        ``k``, the instant the fast stage ran at.
    slot : int
        ``k + tau_s``, the slot committed.
    x_predicted : (n_x,) ndarray
        ``xhat(k + tau_s)`` (eq. 18), where the input was certified.
    u_nominal : (n_u,) ndarray
        The proposal filtered (or the fallback's input).
    u : (n_u,) ndarray
        The shield's answer, committed to ``slot``.
    proposal_source : {"proposal", "backup_policy", "held"}
        A proposal was given; the fast backup policy; the last proposal held.
    shield_active, certified : bool
        The shield modified the proposal; the answer was certified at ``x_predicted``.
    psi : float
        ``min_i psi_r^i(x_predicted, u)``.
    accepted : bool
        The commit reached the buffer before its slot's release time (else it was refused,
        a fast-stage overrun, and the slot releases its backup).
    backups : int
        Certified backups chained for the slots after ``slot``.
    """

    instant: int
    slot: int
    x_predicted: FloatArray
    u_nominal: FloatArray
    u: FloatArray
    proposal_source: str
    shield_active: bool
    certified: bool
    psi: float
    accepted: bool
    backups: int


class FastStage:
    """The certified fast stage of the runtime, one instant per :meth:`step`.

    Parameters
    ----------
    system : DiscreteSystem
        The model (prediction, backup chain).
    barriers : sequence of HighOrderCBF
    filter : callable
        ``(x, u_H) -> ShieldResult``: :meth:`CompiledFilter.filter` or :meth:`Shield.filter`.
    shield_delay : int
        ``tau_s >= 1``.
    backup_chain : int
        Certified backups chained with each commit.
    fallback : callable, optional
        ``x -> u``: the input filtered when no proposal is given (and the backup chain's
        nominal); default: hold the last proposal.
    allow_uncertified : bool
        The shield's ``best_effort`` policy (Step 2 goes on with uncertified inputs, flagged).
    """

    def __init__(self, system: DiscreteSystem, barriers: Sequence[HighOrderCBF],
                 filter: Callable[[Any, Any], ShieldResult], *, shield_delay: int = 1,
                 backup_chain: int = 1, fallback: Callable[[FloatArray], Any] | None = None,
                 allow_uncertified: bool = False) -> None:
        self.system = system
        self.barriers = tuple(barriers)
        self.filter = filter
        self.tau_s = int(shield_delay)
        self.backup_chain = int(backup_chain)
        self.fallback = fallback
        self.allow_uncertified = bool(allow_uncertified)
        self._predict = FastFunction(Predictor(system, self.tau_s).function)
        self._f = FastFunction(system.function)
        self._buffer: ActuatorBuffer | None = None
        self._last_proposal = np.zeros(system.n_u)
        self._plan = np.zeros(system.n_u * self.tau_s)

    @classmethod
    def from_shield(cls, system: DiscreteSystem, shield: Shield | CompiledFilter,
                    **kw: Any) -> FastStage:
        """A fast stage on a :class:`Shield` (its Python filter) or a
        :class:`CompiledFilter` (the native call)."""
        base = shield.shield if isinstance(shield, CompiledFilter) else shield
        return cls(system, base.barriers, shield.filter,
                   allow_uncertified=base.on_infeasible == "best_effort", **kw)

    @property
    def buffer(self) -> ActuatorBuffer:
        if self._buffer is None:
            raise InvalidInputError("call reset(x0) first (Step 2 loads the first slots)")
        return self._buffer

    def _validated(self, fn: Callable[[FloatArray], Any], x: FloatArray) -> FloatArray:
        return as_nominal_output(fn(x.copy()), self.system.n_u, "fallback(x)", state=x)

    def reset(self, x0: Any, nominal: Callable[[FloatArray], Any] | None = None) -> bool:
        """Step 2: chained-permissive inputs for slots ``0 .. tau_s - 1`` and their backups.

        ``nominal`` gives the inputs the chain filters (default: the fallback, else zero).
        Slot 0 is released by :meth:`release` ``(0)``.

        Returns
        -------
        bool
            The initial inputs are certified.

        Raises
        ------
        UnsafeInitialStateError
            ``x0`` is outside ``C_hat``.
        ShieldInfeasible
            Under ``on_infeasible="raise"``, no permissive input on the chain.
        """
        x0 = as_vector(x0, self.system.n_x, "x0")
        n_u, tau_s, L = self.system.n_u, self.tau_s, self.backup_chain
        first = nominal if nominal is not None else self.fallback

        def first_input(x: FloatArray) -> FloatArray:
            return self._validated(first, x) if first is not None else np.zeros(n_u)

        init = initial_inputs(self.system, self.barriers, self.filter, first_input, x0,
                              tau_s + L, allow_uncertified=self.allow_uncertified)
        buffer = ActuatorBuffer(n_u)
        buffer.load_initial(init.inputs[:tau_s], certified=init.certified,
                            backups=[(init.inputs[i], init.results[i].certified)
                                     for i in range(tau_s, tau_s + L)])
        self._buffer = buffer
        self._last_proposal = init.results[tau_s - 1].u_nominal.copy()
        return bool(init.certified)

    def release(self, k: int) -> Release:
        """Release slot ``k`` (in order, one per instant)."""
        return self.buffer.release(k)

    def planned(self, slot: int) -> FloatArray:
        """The input ``slot`` releases as things stand."""
        return self.buffer.planned(slot)

    def step(self, k: int, x: Any, proposal: Any = None, *, deadline: float = math.inf,
             clock: Callable[[], float] | None = None) -> Commit:
        """Predict ``xhat(k + tau_s)`` from ``x(k)``, filter the proposal, commit, chain.

        Parameters
        ----------
        k : int
            The instant; slot ``k`` must have been released.
        x : (n_x,) array_like
            The measured state ``x(k)``.
        proposal : (n_u,) array_like, optional
            The nominal's proposal for slot ``k + tau_s``; None: the fallback policy at the
            predicted state, else the last proposal held.
        deadline : float
            The release time of slot ``k + tau_s``; a commit reaching the buffer later (on
            ``clock``) is refused (``accepted=False``).
        clock : callable, optional
            ``() -> seconds``, the time of the commit; default ``time.monotonic``.
        """
        buffer = self.buffer
        if buffer.next_slot != k + 1:
            raise InvalidInputError(f"step({k}) needs slot {k} released last, the buffer is "
                                    f"at slot {buffer.next_slot}")
        n_u, tau_s = self.system.n_u, self.tau_s
        xv = as_vector(x, self.system.n_x, f"x({k})")
        last = buffer.last
        assert last is not None
        plan = self._plan
        plan[:n_u] = last.u
        for i in range(1, tau_s):
            plan[i * n_u:(i + 1) * n_u] = buffer.planned(k + i)
        xh = self._predict(xv, plan)[0].copy()
        if proposal is not None:
            uh = as_vector(proposal, n_u, "proposal")
            self._last_proposal = uh.copy()
            source = "proposal"
        elif self.fallback is not None:
            uh, source = self._validated(self.fallback, xh), "backup_policy"
        else:
            uh, source = self._last_proposal.copy(), "held"
        result = self.filter(xh, uh)
        j = k + tau_s
        ok = buffer.commit(j, result.u, certified=result.certified, at=(clock or time.monotonic)(),
                           deadline=deadline)
        chained = 0
        if ok and self.backup_chain:
            backups = self._chain(xh, result)
            buffer.chain_backups(j, backups)
            chained = len(backups)
        return Commit(instant=k, slot=j, x_predicted=xh, u_nominal=uh, u=result.u.copy(),
                      proposal_source=source, shield_active=bool(result.modified),
                      certified=bool(result.certified), psi=float(result.psi), accepted=ok,
                      backups=chained)

    def _chain(self, x_pred: FloatArray, result: ShieldResult) -> list[tuple[FloatArray, bool]]:
        out: list[tuple[FloatArray, bool]] = []
        x, u = x_pred, result.u
        for _ in range(self.backup_chain):
            x = self._f(x, u)[0].copy()
            try:
                uh = self._validated(self.fallback, x) if self.fallback is not None else u
                res = self.filter(x, uh)
            except ShieldInfeasible:
                break
            if not res.certified:
                break
            u = res.u
            out.append((u, True))
        return out
