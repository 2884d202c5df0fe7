"""Pickling and deep-copying of objects that hold CasADi expressions (private).

``casadi.Function`` pickles by itself (CasADi serialises it), but ``casadi.SX`` does not
(outside a ``casadi.global_pickle_context``), and an expression pickled on its own would
lose its symbols: ``barrier.psi_exprs`` must stay written in ``barrier.system.x_sym``
after a round trip, or ``ca.substitute`` and ``ca.jacobian`` on them silently go wrong.

:class:`SymbolicState` is a mixin with ``__getstate__``/``__setstate__`` that work on
*every* attribute, whatever attributes a class gains later:

* attributes named ``*_sym`` holding a purely symbolic ``SX`` are the object's **own
  symbols**; the pure symbols ``*_sym`` of attributes that are themselves
  :class:`SymbolicState` objects (``barrier.system``) are **foreign symbols**;
* every other ``SX`` attribute (or tuple/list of them) is an expression of those symbols;
  all of them are packed into one ``casadi.Function`` (own and foreign symbols in, the
  expressions out) and serialised as one string. Unpickling evaluates that function on the
  new own symbols (the deserialised function's inputs, same names) and on the restored
  foreign symbols, so every identity between symbols survives the round trip;
* attributes listed in ``_pickle_drop`` (user callables such as lambdas, which pickle
  cannot carry) are restored as ``None``; everything else pickles as usual (``Function``
  by CasADi's serialisation, :class:`~delayshield._fast.FastFunction` by rebuilding its
  buffers).

``copy.deepcopy`` goes through the same two methods.

Security: unpickling runs code. Any pickle can call arbitrary callables while it loads (that
is how pickle rebuilds objects), and ours deserialise CasADi functions and may build and load
native code (through the verified cache). The documentation says so wherever pickling is
described (docs/gym.rst, the README, the docstrings of the picklable classes): only
unpickle data from a source you trust, as NumPy's and PyTorch's documentation say.
"""

from __future__ import annotations

from typing import Any, ClassVar

import casadi as ca

from ._casadi_lock import casadi_guarded

__all__ = ["SymbolicState"]

_OWN, _FOREIGN = "own", "foreign"


def _is_symbol(name: str, value: Any) -> bool:
    return name.endswith("_sym") and isinstance(value, ca.SX) and value.is_valid_input()


def _flatten(value: Any) -> tuple[Any, list[ca.SX]] | None:
    """``(structure, leaves)`` of an SX or a (nested) tuple/list of SX; None otherwise."""
    if isinstance(value, ca.SX):
        return "sx", [value]
    if isinstance(value, (tuple, list)) and value:
        parts, leaves = [], []
        for item in value:
            sub = _flatten(item)
            if sub is None:
                return None
            parts.append(sub[0])
            leaves.extend(sub[1])
        return (type(value).__name__, parts), leaves
    return None


def _unflatten(structure: Any, leaves: list[ca.SX]) -> Any:
    if structure == "sx":
        return leaves.pop(0)
    kind, parts = structure
    items = [_unflatten(p, leaves) for p in parts]
    return tuple(items) if kind == "tuple" else items


class SymbolicState:
    """Mixin: pickle/deep-copy every attribute, CasADi ``SX`` expressions included."""

    _pickle_drop: ClassVar[tuple[str, ...]] = ()
    """Attributes restored as ``None`` (user callables, which cannot be pickled)."""

    @casadi_guarded
    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        inputs: list[ca.SX] = []
        sources: list[tuple[str, str, str]] = []  # (kind, attribute, attribute of attribute)
        for name, value in list(state.items()):
            if _is_symbol(name, value):
                inputs.append(value)
                sources.append((_OWN, name, ""))
                del state[name]
            elif isinstance(value, SymbolicState):
                for sub, sym in vars(value).items():
                    if _is_symbol(sub, sym):
                        inputs.append(sym)
                        sources.append((_FOREIGN, name, sub))
        outputs: list[ca.SX] = []
        layout: list[tuple[str, Any, int]] = []
        for name, value in list(state.items()):
            flat = _flatten(value)
            if flat is None:
                continue
            layout.append((name, flat[0], len(flat[1])))
            outputs.extend(flat[1])
            del state[name]
        for name in self._pickle_drop:
            if name in state:
                state[name] = None
        if inputs or outputs:
            try:
                packed = ca.Function("pickled_state", inputs, outputs)
            except RuntimeError as exc:
                raise TypeError(
                    f"cannot pickle this {type(self).__name__}: an SX attribute depends on "
                    f"symbols other than its own and its components' '*_sym' ({exc})"
                ) from None
            state["__casadi_state__"] = (packed.serialize(), sources, layout)
        return state

    @casadi_guarded
    def __setstate__(self, state: dict[str, Any]) -> None:
        state = dict(state)
        packed_state = state.pop("__casadi_state__", None)
        self.__dict__.update(state)
        if packed_state is None:
            return
        text, sources, layout = packed_state
        packed = ca.Function.deserialize(text)
        inputs: list[ca.SX] = []
        for i, (kind, name, sub) in enumerate(sources):
            if kind == _OWN:
                symbol = packed.sx_in(i)
                setattr(self, name, symbol)
            else:
                symbol = getattr(getattr(self, name), sub)
            inputs.append(symbol)
        outputs = list(packed.call(inputs)) if layout else []
        for name, structure, _count in layout:
            setattr(self, name, _unflatten(structure, outputs))
