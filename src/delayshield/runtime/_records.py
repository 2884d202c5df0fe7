"""Immutable records that are cheap to make (the fast stage makes several per instant).

A frozen dataclass sets each field through ``object.__setattr__`` (about 0.1-0.2 us a
field on Python 3.11): a 17-field :class:`~delayshield.runtime.fast.Commit` cost 2-4 us,
more than the native fast stage's own step. A :class:`FrozenRecord` keeps its fields in one
tuple (one ``object.__setattr__``) and reads them through properties: immutable,
picklable, with ``replace``, ``==`` over the fields and a dataclass style ``repr``.
"""

from __future__ import annotations

from dataclasses import FrozenInstanceError
from typing import Any, ClassVar, TypeVar

__all__ = ["FrozenRecord", "field_properties"]

R = TypeVar("R", bound="FrozenRecord")
_set = object.__setattr__


class FrozenRecord:
    """Base of the immutable records: subclasses list ``_fields`` and make ``_v``."""

    __slots__ = ("_v",)
    _fields: ClassVar[tuple[str, ...]] = ()
    _defaults: ClassVar[dict[str, Any]] = {}
    _v: tuple[Any, ...]

    def __setattr__(self, name: str, value: Any) -> None:
        raise FrozenInstanceError(f"cannot assign to field {name!r}")

    def __delattr__(self, name: str) -> None:
        raise FrozenInstanceError(f"cannot delete field {name!r}")

    def replace(self: R, **changes: Any) -> R:
        """A copy with some fields changed (as :func:`dataclasses.replace`)."""
        unknown = set(changes) - set(self._fields)
        if unknown:
            raise TypeError(f"{type(self).__name__} has no field(s) {sorted(unknown)}")
        new = object.__new__(type(self))
        _set(new, "_v", tuple(changes.get(n, v) for n, v in zip(self._fields, self._v,
                                                                strict=True)))
        return new

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return bool(self._v == other._v)

    __hash__ = None  # type: ignore[assignment]  # fields hold arrays

    def __repr__(self) -> str:
        body = ", ".join(f"{n}={v!r}" for n, v in zip(self._fields, self._v, strict=True))
        return f"{type(self).__name__}({body})"

    def __reduce__(self) -> tuple[Any, ...]:
        return (_rebuild, (type(self), self._v))


def _rebuild(cls: type[R], values: tuple[Any, ...]) -> R:
    new = object.__new__(cls)
    _set(new, "_v", tuple(values))
    return new


def field_properties(cls: type[R]) -> type[R]:
    """Class decorator: a read-only property per name of ``cls._fields``."""
    for i, name in enumerate(cls._fields):
        def get(self: FrozenRecord, _i: int = i) -> Any:
            return self._v[_i]

        setattr(cls, name, property(get, doc=f"The record's {name}."))
    return cls
