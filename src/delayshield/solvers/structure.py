"""How ``psi_r`` depends on the input ``u``, found symbolically once at construction.

The shield's projection (eq. 21) is easy or hard depending on how each ``psi_r^i(x, u)``
depends on ``u``. :func:`analyse_barrier` decides, from the CasADi expression of
``psi_r``, which of these classes it belongs to:

* ``"affine"``: ``psi_r = a(x) + g(x)^T u`` (the Jacobian in ``u`` does not depend on
  ``u``; for example a linear model and a half-space barrier);
* ``"quadratic"``: ``psi_r = a(x) + g(x)^T u + u^T Q(x) u`` (the Hessian in ``u`` does not
  depend on ``u``; for example a double integrator and a disc barrier);
* ``"trig-affine"`` (one input): ``psi_r = A(x) + B(x) cos(c u) + C(x) sin(c u)`` with a
  constant frequency ``c`` (the unicycle's ``psi_2`` with ``c = T``);
* ``"general"``: anything else.

Every class is *proved* from the expression graph, never guessed from samples: the
dependence tests are CasADi's structural (sparsity-based) ones, which can only
over-report a dependence, so a barrier that depends on ``u`` in a simple way but is
written in a complicated one is classified ``"general"`` (still solved correctly, by the
general solver), never the other way round. The trig-affine test rewrites the graph with
the angles ``w_k = a_k(x) + c_k u`` of every ``cos``/``sin`` that depends on ``u``
replaced by symbols ``P_k = cos(w_k)``, ``Q_k = sin(w_k)``; the result must no longer
depend on ``u``, all ``|c_k|`` must be equal, and it must be a polynomial of degree at most
two in ``(P_k, Q_k)`` whose squares enter as ``P_k^2 + Q_k^2`` (which is 1) and without
products of different angles (checked on constant coefficients). Then the coefficients
``A, B, C`` follow in closed form as CasADi functions of ``x`` (the angle-addition
formulas), and a numeric spot check at construction guards the rewrite itself.

The coefficient functions are what the exact solvers of :mod:`delayshield.solvers.exact`
evaluate at each step (in Python, and compiled into the native library).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import casadi as ca
import numpy as np

from .._casadi_lock import casadi_guarded
from ..interval import replay

__all__ = ["KINDS", "BarrierStructure", "ShieldStructure", "analyse_barrier",
           "analyse_barriers", "combine_structures"]

Kind = Literal["affine", "quadratic", "trig-affine", "general"]
KINDS: tuple[Kind, ...] = ("affine", "quadratic", "trig-affine", "general")
"""The classes, from the simplest to the most general."""


@dataclass(frozen=True)
class BarrierStructure:
    """The class of one ``psi_r^i`` in ``u`` (see the module docstring).

    Attributes
    ----------
    name : str
        The barrier's name.
    kind : {"affine", "quadratic", "trig-affine", "general"}
    frequency : float or None
        ``c`` of ``A + B cos(c u) + C sin(c u)`` (``c > 0``) for ``"trig-affine"``.
    convex : bool
        The permissive set ``{u | psi_r^i(x, u) >= delta}`` is convex for every ``x``:
        affine, or quadratic with a constant negative semi-definite Hessian.
    coefficients : casadi.Function or None
        ``x -> coefficients`` for the closed-form solvers: ``[a, g]`` (affine, ``g`` of
        size ``n_u``), ``[a, g, vec(Q)]`` (quadratic, ``psi = a + g^T u + u^T Q u``,
        ``Q`` symmetric, column-major) or ``[A, B, C]`` (trig-affine); None for general.
    """

    name: str
    kind: Kind
    frequency: float | None = None
    convex: bool = False
    coefficients: ca.Function | None = field(default=None, compare=False, repr=False)


@dataclass(frozen=True)
class ShieldStructure:
    """The classes of all barriers of a shield and what the shield's solver guarantees.

    Attributes
    ----------
    barriers : tuple of BarrierStructure
        One per barrier, in the shield's order.
    kind : {"affine", "quadratic", "trig-affine", "general"}
        The overall class: the most general of the barriers' (for one input, a mixture of
        affine, quadratic and trig-affine barriers is still solved in closed form).
    n_u : int
        Number of inputs.
    closed_form : bool
        One input and every barrier affine, quadratic or trig-affine: the permissive set is
        computed as a union of intervals in closed form.
    convex : bool
        Every barrier's permissive set is convex (so is their intersection with the box).
    nearest : {"global", "grid", "local"}
        What "nearest" means for the default solver: ``"global"`` (exact: closed forms,
        the exact QP, or a convex problem), ``"grid"`` (globally nearest except inside
        permissive windows narrower than the scalar search's grid spacing) or ``"local"``
        (a local minimum of the distance, best of several starts).
    """

    barriers: tuple[BarrierStructure, ...]
    kind: Kind
    n_u: int
    closed_form: bool
    convex: bool
    nearest: Literal["global", "grid", "local"]


def combine_structures(barriers: tuple[BarrierStructure, ...], n_u: int) -> ShieldStructure:
    """The :class:`ShieldStructure` of a shield on these barriers."""
    kind = max((b.kind for b in barriers), key=KINDS.index)
    closed = n_u == 1 and kind != "general"
    convex = all(b.convex for b in barriers)
    if closed or (n_u > 1 and convex and kind in ("affine", "quadratic")):
        nearest: Literal["global", "grid", "local"] = "global"
    elif n_u == 1:
        nearest = "grid"
    else:
        nearest = "local"
    return ShieldStructure(barriers=barriers, kind=kind, n_u=n_u, closed_form=closed,
                           convex=convex, nearest=nearest)


@casadi_guarded
def analyse_barrier(name: str, psi: ca.SX, x: ca.SX, u: ca.SX) -> BarrierStructure:
    """The class of ``psi(x, u)`` in ``u`` (one scalar SX expression of the symbols ``x``
    and ``u``); :func:`analyse_barriers` for several."""
    return analyse_barriers([(name, psi)], x, u)[0]


@casadi_guarded
def analyse_barriers(items: list[tuple[str, ca.SX]], x: ca.SX, u: ca.SX) -> list[
        BarrierStructure]:
    """The classes of several ``psi(x, u)`` (``(name, expression)`` pairs).

    Barriers whose expression graphs have the same shape (the same operations on the same
    operands, only the numeric constants differ: a hundred discs) are analysed once, on a
    template whose constants are symbols ``kappa``; each barrier's classification is then
    confirmed by evaluating the template's side conditions (angle frequencies, cancelling
    coefficients, the Hessian's sign) at its own constants.
    """
    groups: dict[tuple[object, ...], list[int]] = {}
    functions = []
    for k, (_, psi) in enumerate(items):
        fn = ca.Function("psi", [x, u], [psi])
        functions.append(fn)
        key = tuple((fn.instruction_id(i), tuple(fn.instruction_input(i)),
                     tuple(fn.instruction_output(i))) for i in range(fn.n_instructions()))
        groups.setdefault(key, []).append(k)
    out: list[BarrierStructure | None] = [None] * len(items)
    for members in groups.values():
        template = _Template(functions[members[0]], x, u)
        for k in members:
            out[k] = template.instantiate(items[k][0], functions[k])
    return [s for s in out if s is not None]


def _is_zero_or_kappa(expr: ca.SX, free: ca.SX) -> ca.SX | None:
    """``expr`` if it is a function of the constants only (no ``free`` symbol): the side
    condition ``expr == 0`` is then checked per barrier; structurally zero gives ``0``."""
    if expr.is_zero():
        return ca.SX(0.0)
    if ca.depends_on(expr, free):
        return None
    return expr


class _Refused(Exception):
    """A rewrite hook refuses the expression (it is not of the class looked for)."""


class _Template:
    """The symbolic analysis of one expression shape, constants as symbols ``kappa``."""

    @casadi_guarded
    def __init__(self, fn: ca.Function, x: ca.SX, u: ca.SX) -> None:
        self.x, self.u = x, u
        self.n_u = u.numel()
        self.const_ids = [i for i in range(fn.n_instructions())
                          if fn.instruction_id(i) == ca.OP_CONST]
        kappa = ca.SX.sym("kappa", len(self.const_ids))
        self.kappa = kappa
        psi = self._rebuild(fn)
        self.kind: Kind = "general"
        self.coef: ca.Function | None = None
        self.q: ca.Function | None = None
        self.conditions: ca.Function | None = None  # must all be exactly 0
        self.slopes: ca.Function | None = None  # must all have the same modulus
        n_u = self.n_u
        zero_u = ca.DM.zeros(n_u)
        jac = ca.jacobian(psi, u)
        if not ca.depends_on(jac, u):
            g = ca.substitute(jac, u, zero_u).T
            a0 = ca.substitute(psi, u, zero_u)
            self.kind = "affine"
            self.coef = ca.Function("coef", [x, kappa], [ca.densify(ca.vertcat(a0, g))])
            return
        hess, _ = ca.hessian(psi, u)
        if not ca.depends_on(hess, u):
            g = ca.substitute(jac, u, zero_u).T
            a0 = ca.substitute(psi, u, zero_u)
            q = 0.5 * ca.substitute(hess, u, zero_u)
            q = 0.5 * (q + q.T)
            self.kind = "quadratic"
            self.coef = ca.Function("coef", [x, kappa],
                                    [ca.densify(ca.vertcat(a0, g, ca.vec(q)))])
            if not ca.depends_on(q, x):
                self.q = ca.Function("q", [kappa], [ca.densify(q)])
            return
        if n_u == 1:
            found = _trig_affine(psi, x, u, kappa)
            if found is not None:
                slopes, conditions, abc = found
                self.kind = "trig-affine"
                self.slopes = ca.Function("slopes", [kappa], [ca.densify(slopes)])
                self.conditions = ca.Function("conditions", [kappa],
                                              [ca.densify(conditions)])
                self.coef = ca.Function("coef", [x, kappa], [ca.densify(abc)])

    def _rebuild(self, fn: ca.Function) -> ca.SX:
        """``fn``'s expression with its constants replaced by ``kappa`` (in order)."""
        index = {k: j for j, k in enumerate(self.const_ids)}
        return replay(fn, [self.x, self.u], constant=lambda k: self.kappa[index[k]])[0]

    @casadi_guarded
    def instantiate(self, name: str, fn: ca.Function) -> BarrierStructure:
        """The structure of the barrier ``fn`` (this shape, its own constants)."""
        kv = ca.DM([fn.instruction_constant(i) for i in self.const_ids])
        x = self.x
        if self.kind == "general" or self.coef is None:
            return BarrierStructure(name=name, kind="general")
        coef = ca.Function(f"coef_{_c_name(name)}", [x], [self.coef(x, kv)])
        if self.kind == "affine":
            return BarrierStructure(name=name, kind="affine", convex=True, coefficients=coef)
        if self.kind == "quadratic":
            convex = False
            if self.q is not None:
                qv = np.asarray(self.q(kv), dtype=float).reshape(self.n_u, self.n_u)
                convex = bool(np.all(np.linalg.eigvalsh(qv) <= 0.0))
            return BarrierStructure(name=name, kind="quadratic", convex=convex,
                                    coefficients=coef)
        assert self.slopes is not None and self.conditions is not None
        slopes = np.abs(np.asarray(self.slopes(kv), dtype=float).reshape(-1))
        zeros = np.asarray(self.conditions(kv), dtype=float).reshape(-1)
        c = float(slopes[0])
        if not (np.all(np.isfinite(slopes)) and c > 0.0
                and np.all(np.abs(slopes - c) <= 4 * np.finfo(float).eps * c)
                and np.all(zeros == 0.0)):
            return BarrierStructure(name=name, kind="general")
        psi = fn(x, self.u)
        if not _spot_check(psi, x, self.u, coef, c):
            return BarrierStructure(name=name, kind="general")
        return BarrierStructure(name=name, kind="trig-affine", frequency=c, coefficients=coef)


def _c_name(name: str) -> str:
    """``name`` as a valid CasADi function name fragment."""
    parts = "".join(ch if ch.isalnum() else " " for ch in name).split()
    return "_".join(parts) or "psi"


def _trig_affine(psi: ca.SX, x: ca.SX, u: ca.SX, kappa: ca.SX) -> tuple[
        ca.SX, ca.SX, ca.SX] | None:
    """``(slopes, conditions, [A; B; C])`` if ``psi = A + B cos(c u) + C sin(c u)`` holds
    whenever every slope has modulus ``c`` and every condition is 0 (functions of the
    constants ``kappa``; checked per barrier)."""
    fn = ca.Function("psi", [x, u, kappa], [psi])
    ins = [x, u, kappa]
    free = ca.vertcat(x, u)
    angles: list[tuple[ca.SX, ca.SX, ca.SX, ca.SX, ca.SX]] = []  # (arg, P, Q, a0, slope)

    def angle_symbols(arg: ca.SX) -> tuple[ca.SX, ca.SX] | None:
        for known, p_sym, q_sym, _, _ in angles:
            if ca.is_equal(known, arg, 64):
                return p_sym, q_sym
        if angles and ca.depends_on(arg, ca.vertcat(*[a[1] for a in angles],
                                                    *[a[2] for a in angles])):
            return None  # an angle inside an angle
        slope = ca.jacobian(arg, u)
        if ca.depends_on(slope, free):
            return None  # not affine in u with a constant slope
        k = len(angles)
        p_sym, q_sym = ca.SX.sym(f"P{k}"), ca.SX.sym(f"Q{k}")
        angles.append((arg, p_sym, q_sym, ca.substitute(arg, u, ca.DM.zeros(1)), slope))
        return p_sym, q_sym

    def trig(op: int, vals: list[ca.SX]) -> ca.SX | None:
        if op not in (ca.OP_COS, ca.OP_SIN) or not ca.depends_on(vals[0], u):
            return None
        syms = angle_symbols(vals[0])
        if syms is None:
            raise _Refused
        return syms[0] if op == ca.OP_COS else syms[1]

    try:
        out = replay(fn, ins, operation=trig)[0]
    except _Refused:
        return None
    if not angles or ca.depends_on(out, u):
        return None
    w = ca.vertcat(*[ca.vertcat(a[1], a[2]) for a in angles])
    hess, grad = ca.hessian(out, w)
    if ca.depends_on(hess, w):
        return None  # of degree > 2 in the cosines and sines
    n = len(angles)
    conditions: list[ca.SX] = []
    for i in range(n):
        for j in range(n):
            block = hess[2 * i: 2 * i + 2, 2 * j: 2 * j + 2]
            # products of different angles vanish; within one angle the squares enter as
            # P^2 + Q^2 (which is 1) and there is no P Q term
            need = ([block[r, c] for r in range(2) for c in range(2)] if i != j
                    else [block[0, 1], block[1, 0], block[0, 0] - block[1, 1]])
            for expr in need:
                cond = _is_zero_or_kappa(expr, free)
                if cond is None:
                    return None
                conditions.append(cond)
    zero_w = ca.DM.zeros(2 * n)
    grad0 = ca.substitute(grad, w, zero_w)
    a_coef = ca.substitute(out, w, zero_w)
    b_coef = ca.SX(0.0)
    c_coef = ca.SX(0.0)
    for i, (_, _, _, a0, slope) in enumerate(angles):
        # P^2 + Q^2 = 1: the square terms 1/2 h (P^2 + Q^2) add the constant 1/2 h
        a_coef = a_coef + 0.5 * ca.substitute(hess[2 * i, 2 * i], w, zero_w)
        p_k, q_k = grad0[2 * i], grad0[2 * i + 1]
        s = ca.sign(slope)
        # cos(a0 + c_k u) = cos a0 cos(cu) - s sin a0 sin(cu); sin(...) = sin a0 cos(cu)
        # + s cos a0 sin(cu), with c = |c_k| and s the sign of c_k
        b_coef = b_coef + p_k * ca.cos(a0) + q_k * ca.sin(a0)
        c_coef = c_coef + s * (q_k * ca.cos(a0) - p_k * ca.sin(a0))
    if ca.depends_on(ca.vertcat(a_coef, b_coef, c_coef), ca.vertcat(u, w)):
        return None
    slopes = ca.vertcat(*[a[4] for a in angles])
    return slopes, ca.vertcat(ca.SX(0.0), *conditions), ca.vertcat(a_coef, b_coef, c_coef)


def _spot_check(psi: ca.SX, x: ca.SX, u: ca.SX, coef: ca.Function, c: float) -> bool:
    """The closed form agrees with ``psi`` at a few points (a guard on the rewrite)."""
    rng = np.random.default_rng(0)
    n_x = x.numel()
    xs = rng.standard_normal((4, n_x))
    us = [float(v) / c for v in np.asarray(rng.uniform(-math.pi, math.pi, size=xs.shape[0]))]
    fpsi = ca.Function("psi", [x, u], [psi])
    for xv, uv in zip(list(xs), us, strict=True):
        ref = float(fpsi(xv, uv))
        a, b, cc = (float(v) for v in np.asarray(coef(xv), dtype=float).reshape(-1))
        if not all(math.isfinite(v) for v in (ref, a, b, cc)):
            continue
        got = a + b * math.cos(c * uv) + cc * math.sin(c * uv)
        scale = abs(a) + abs(b) + abs(cc) + abs(ref) + 1.0
        if abs(got - ref) > 1e-9 * scale:
            return False
    return True
