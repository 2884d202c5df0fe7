"""Vectorised closed-loop rollouts: many initial states of one configuration in lockstep.

Every time step is one native call for all live rollouts (``ds_step_batch``: predictor,
nominal controller, permissive test and, for one input, the exact scalar solver, compiled
from the same sources as the compiled backend of
:class:`~delayshield.controller.SafeController`) plus one vectorised CasADi call for the
plant (``f.map(n)``). Rollouts whose step needs Python (an active step with several inputs,
or no permissive input) are handed to the controller's Python shield one by one, exactly as
:func:`~delayshield.simulate.simulate` would.

The result of each rollout equals that of :func:`~delayshield.simulate.simulate` with the
compiled backend (tested): the per-rollout loop is the reference and the fallback.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .._fast import FastFunction
from ..controller import ShieldedController
from ..errors import DelayShieldError, ShieldInfeasible
from ..native import STATUS_BAD_NOMINAL, STATUS_INFEASIBLE, STATUS_MODIFIED
from ..simulate import clipped_to_bounds
from ..system import DiscreteSystem

__all__ = ["BatchOutcome", "batch_supported", "simulate_batch"]


@dataclass(frozen=True, kw_only=True)
class BatchOutcome:
    """Per-rollout results of :func:`simulate_batch` (index ``k`` = rollout ``k``)."""

    states: list[NDArray[np.float64]]  # (k_i + 1, n_x) each
    h: list[NDArray[np.float64]]
    shield_active: list[NDArray[np.bool_]]
    clipped: list[NDArray[np.bool_]]  # active steps that only clipped u_H to the bounds
    stop_reason: list[str]
    started: list[bool]
    errors: list[str | None]


def batch_supported(controller: Any) -> bool:
    """Whether ``controller`` can run vectorised (compiled step with a symbolic nominal)."""
    compiled = getattr(controller, "compiled", None)
    return isinstance(controller, ShieldedController) and compiled is not None and (
        compiled.has_nominal) and controller.nominal_mode != "python"


def simulate_batch(
    plant: DiscreteSystem,
    controller: ShieldedController,
    x0s: NDArray[np.float64],
    steps: int,
    delay: int,
    disturbances: Sequence[Callable[[int, NDArray[np.float64]], Any] | None] | None = None,
) -> BatchOutcome:
    """Run ``len(x0s)`` closed loops of ``controller`` on ``plant`` in lockstep.

    Same semantics as calling :func:`~delayshield.simulate.simulate` once per initial state
    (initial inputs from ``controller.reset``, plant delay ``delay`` with the same buffer
    padding rule, optional per-rollout disturbance callables).
    """
    if not batch_supported(controller):
        raise DelayShieldError("simulate_batch needs a compiled controller with a symbolic "
                               "nominal (trace_nominal=True) in mode compensated/uncompensated")
    native = controller.compiled
    assert native is not None
    shield = controller.filter_shield
    x0s = np.asarray(x0s, dtype=float)
    n, n_x, n_u = x0s.shape[0], plant.n_x, plant.n_u
    dist: list[Callable[[int, NDArray[np.float64]], Any] | None] = (
        list(disturbances) if disturbances is not None else [None] * n)
    if len(dist) != n:
        raise DelayShieldError(f"disturbances must have one entry per rollout ({n}), got "
                               f"{len(dist)}")

    # Step 2: one native call for all rollouts where the library has it (the controller's
    # own reset decides the rest, and checks the traced nominal once).
    buf = np.zeros((n, native.buffer_size))
    # the plant's FIFO, slot-major: pbuf[j] holds the n rollouts' inputs of one slot
    pbuf = np.zeros((max(delay, 1), n, n_u))
    alive = np.ones(n, dtype=np.int32)
    started: list[bool] = [True] * n
    errors: list[str | None] = [None] * n
    solver_states: list[Any] = [None] * n
    chain = controller.delay
    native_inputs = None
    if native.native_reset and n:
        try:
            controller.reset(x0s[0])
        except DelayShieldError:
            pass
        if controller.nominal_mode == "python":
            raise DelayShieldError("simulate_batch needs a traced nominal that agrees with "
                                   "its Python call; run simulate() per rollout instead")
        if controller.nominal_mode == "fused":
            native_inputs = np.zeros((n, n_u * max(chain, 1)))
            reset_status = np.zeros(n, dtype=np.int32)
            native.reset_batch(np.ascontiguousarray(x0s), native_inputs, reset_status)
    # a back-end with memory (warm starts) is reset and saved per rollout, as in a run of
    # its own; one without (the exact solvers) has nothing to save
    solver = shield.solver
    stateful = callable(getattr(solver, "reset", None)) or callable(
        getattr(solver, "get_state", None))
    fast = np.zeros(n, dtype=bool)
    if native_inputs is not None and chain > 0 and not stateful:
        # Step 2 answered natively: the rows' buffers in one go (the loop below does the
        # same row by row for the others)
        fast = reset_status <= STATUS_MODIFIED
        rows = np.flatnonzero(fast)
        initial_all = native_inputs[rows, : n_u * chain].reshape(rows.size, chain, n_u)
        if controller.horizon > 0:
            buf[rows] = native_inputs[rows, : n_u * chain]
        if delay > chain:
            initial_all = np.concatenate(
                [np.repeat(initial_all[:, :1], delay - chain, axis=1), initial_all], axis=1)
        if delay:
            pbuf[:, rows] = initial_all[:, initial_all.shape[1] - delay :].transpose(1, 0, 2)
    for k in range(n):
        if fast[k]:
            continue
        if native_inputs is not None and reset_status[k] <= STATUS_MODIFIED:
            initial = native_inputs[k, : n_u * chain].reshape(chain, n_u)
        else:
            try:
                initial = np.asarray(controller.reset(x0s[k]), dtype=float).reshape(-1, n_u)
            except DelayShieldError as exc:
                alive[k], started[k], errors[k] = 0, False, type(exc).__name__
                continue
        # each rollout keeps its own back-end memory, as in a run of its own
        shield.reset()
        solver_states[k] = shield.solver_state()
        if controller.horizon > 0:
            buf[k] = initial.ravel()
        if delay > initial.shape[0]:
            if initial.shape[0] == 0:
                alive[k], started[k], errors[k] = 0, False, "InvalidInputError"
                continue
            initial = np.vstack([np.repeat(initial[:1], delay - initial.shape[0], axis=0),
                                 initial])
        if delay:
            pbuf[:, k] = initial[initial.shape[0] - delay :]

    any_disturbance = any(w is not None for w in dist)
    # the plant is the controller's own model (no mismatch): step it natively
    native_plant = plant is controller.system
    plant_map = None if native_plant else FastFunction(plant.function.map(n))
    # states[t] is the (n, n_x) state of every rollout at time t (C-contiguous): the native
    # calls read x(t) and write x(t + 1) there directly
    states = np.empty((steps + 1, n, n_x))
    active = np.zeros((steps, n), dtype=bool)
    clipped = np.zeros((steps, n), dtype=bool)
    model = controller.system
    bounded = model.has_input_bounds
    states[0] = x0s
    out = np.zeros((n, native.out_size))
    status = np.zeros(n, dtype=np.int32)
    applied = np.zeros((n, n_u))
    last = np.full(n, steps)  # completed steps per rollout
    reason = ["completed"] * n
    for k in range(n):
        if not started[k]:
            last[k], reason[k] = 0, "not_started"
    head = 0
    lay = native.step_layout
    s_uh, s_x = lay["u_nominal"], lay["x_predicted"]
    raise_policy = shield.on_infeasible == "raise"
    # the arrays the native calls see, made here (C-contiguous float64/int32, the shapes
    # ds_step_batch and ds_f_batch expect): their addresses once
    row_bytes = n * n_x * states.itemsize
    p_states, p_buf, p_out = states.ctypes.data, buf.ctypes.data, out.ctypes.data
    p_status, p_alive = status.ctypes.data, alive.ctypes.data
    p_applied, p_pbuf = applied.ctypes.data, pbuf.ctypes.data
    slot_bytes = n * n_u * pbuf.itemsize
    ran = 0  # time steps run
    for t in range(steps):
        live = np.flatnonzero(alive)
        if live.size == 0:
            last = np.minimum(last, t)
            break
        ran = t + 1
        x = states[t]
        native.step_batch_unchecked(n, p_states + t * row_bytes, p_buf, p_out, p_status,
                                    p_alive)
        st_live = status[live]
        active[t, live] = st_live == STATUS_MODIFIED
        other = live[st_live > STATUS_MODIFIED]
        for k in map(int, other):
            st = int(status[k])
            u_h, x_hat = out[k, s_uh], out[k, s_x]
            if st >= STATUS_BAD_NOMINAL:
                alive[k], last[k], reason[k] = 0, t, "diverged"
                continue
            if st == STATUS_INFEASIBLE and raise_policy:
                # the native search is exact and the Python one would find the same: stop
                alive[k], last[k], reason[k] = 0, t, "no_permissive_input"
                continue
            s = (np.concatenate([x[k], buf[k]]) if controller.shield_state == "augmented"
                 else x_hat.copy())
            shield.set_solver_state(solver_states[k])
            try:
                if st == STATUS_INFEASIBLE and controller.compiled_filter is not None:
                    result = controller.compiled_filter.filter(s, u_h.copy())
                else:
                    result = shield.filter_validated(s, u_h.copy())
                solver_states[k] = shield.solver_state()
            except ShieldInfeasible as exc:
                finite = exc.state is None or bool(np.all(np.isfinite(exc.state)))
                alive[k], last[k] = 0, t
                reason[k] = "no_permissive_input" if finite else "diverged"
                continue
            out[k, :n_u] = result.u
            active[t, k] = result.modified
            if controller.horizon > 0:
                buf[k, :-n_u] = buf[k, n_u:].copy()
                buf[k, -n_u:] = result.u
        if other.size:
            live = np.flatnonzero(alive)
        u = out[:, :n_u]
        if bounded:
            acted = np.flatnonzero(active[t])
            if acted.size:
                clipped[t, acted] = clipped_to_bounds(u[acted], out[acted][:, s_uh], model)
        x_next = states[t + 1]
        if delay:
            # the plant's FIFO as a ring: slot `head` holds the oldest input u(t - delay),
            # applied now; u takes its place
            p_input = p_pbuf + head * slot_bytes
            if plant_map is not None:
                applied[:] = pbuf[head]
        else:
            applied[:] = u
            p_input = p_applied
        if plant_map is None:
            native.model_step_batch_unchecked(n, p_states + t * row_bytes, p_input,
                                              p_states + (t + 1) * row_bytes)
        else:
            # FastFunction takes arrays shaped like the CasADi matrices: (n_x, n), (n_u, n)
            x_next[:] = plant_map(x.T, applied.T)[0].reshape(n, n_x)
        if delay:
            pbuf[head] = u
            head = (head + 1) % delay
        if any_disturbance:
            for k in map(int, live):
                w = dist[k]
                if w is None:
                    continue
                w_k = np.asarray(w(t, x[k]), dtype=float).reshape(n_x)
                if not np.isfinite(w_k).all():
                    raise DelayShieldError(f"disturbance(t, x) must be finite, got {w_k}")
                x_next[k] = x_next[k] + w_k
        if live.size < n:
            dead = alive == 0
            x_next[dead] = x[dead]
        bad = np.flatnonzero(~np.isfinite(x_next).all(axis=1) & (alive != 0))
        for k in map(int, bad):
            alive[k], last[k], reason[k] = 0, t + 1, "diverged"
    # h of the states the rollouts reached (rows past the last step run are not computed)
    reached = states[: ran + 1]
    h = np.empty((ran + 1) * n)
    native.h_batch(np.ascontiguousarray(
        np.nan_to_num(reached, nan=0.0, posinf=0.0, neginf=0.0).reshape(-1, n_x)), h)
    h = h.reshape(ran + 1, n)
    finite = np.all(np.isfinite(reached), axis=2)
    h[~finite] = np.nan
    return BatchOutcome(
        states=[states[: last[k] + 1, k] for k in range(n)],
        h=[h[: last[k] + 1, k] for k in range(n)],
        shield_active=[active[: last[k], k] for k in range(n)],
        clipped=[clipped[: last[k], k] for k in range(n)],
        stop_reason=reason, started=started, errors=errors,
    )
