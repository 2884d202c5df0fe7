"""Timestamped actuation: every input is committed to a slot and released in that slot.

Nothing is applied on arrival. A commit that reaches the buffer after its slot's release
time is refused (a fast-stage overrun); the slot then releases the certified backup that an
earlier commit chained for it, or, with the chain exhausted, holds the last value (flagged
uncertified).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import NDArray

from ..errors import InvalidInputError
from ._records import FrozenRecord, field_properties

__all__ = ["ActuatorBuffer", "Release", "ReleaseSource"]

FloatArray = NDArray[np.float64]
_set = object.__setattr__
ReleaseSource = Literal["initial", "committed", "backup", "held"]


@field_properties
class Release(FrozenRecord):
    """What the actuator applied in one slot.

    Attributes
    ----------
    slot : int
    u : (n_u,) ndarray
    source : {"initial", "committed", "backup", "held"}
        ``initial``: Step 2's chained-permissive input; ``committed``: the fast stage's
        input, committed in time; ``backup``: the certified backup chained by an earlier
        commit (the slot's own commit was missing or late); ``held``: nothing certified for
        this slot, the last value was held.
    certified : bool
        The input was certified at the state predicted for this slot.
    """

    __slots__ = ()
    _fields = ("slot", "u", "source", "certified")
    if TYPE_CHECKING:
        slot: int
        u: FloatArray
        source: ReleaseSource
        certified: bool

    def __init__(self, slot: int, u: FloatArray, source: ReleaseSource,
                 certified: bool) -> None:
        _set(self, "_v", (slot, u, source, certified))


class ActuatorBuffer:
    """Slots of committed inputs and certified backups, released one per sampling instant.

    Parameters
    ----------
    n_u : int
        Input dimension.

    Examples
    --------
    >>> buf = ActuatorBuffer(1)
    >>> buf.load_initial([[0.5]], certified=True)
    >>> buf.commit(1, [1.0], certified=True, at=0.01, deadline=0.05, backups=[([0.9], True)])
    True
    >>> buf.release(0).source, buf.release(1).source, buf.release(2).source
    ('initial', 'committed', 'backup')
    >>> buf.release(3).source, buf.release(3 + 1).u.tolist()
    ('held', [0.9])
    """

    def __init__(self, n_u: int) -> None:
        self.n_u = int(n_u)
        self._slots: dict[int, tuple[FloatArray, bool, ReleaseSource]] = {}
        self._backups: dict[int, tuple[FloatArray, bool]] = {}
        self._next = 0  # the next slot to release
        self._last: Release | None = None

    @property
    def next_slot(self) -> int:
        """The slot the next :meth:`release` releases."""
        return self._next

    @property
    def last(self) -> Release | None:
        """The last release."""
        return self._last

    def _vec(self, u: object) -> FloatArray:
        v = np.asarray(u, dtype=float).reshape(-1)
        if v.shape != (self.n_u,) or not np.all(np.isfinite(v)):
            raise InvalidInputError(f"an actuator input must be a finite ({self.n_u},) vector, "
                                    f"got {np.asarray(u).tolist()}")
        return v.copy()

    def load_initial(self, inputs: Sequence[object] | FloatArray, *, certified: bool,
                     backups: Sequence[tuple[object, bool]] = ()) -> None:
        """Fill the first slots ``0, ..., len(inputs) - 1`` (Step 2) and their backups."""
        if self._next or self._slots:
            raise InvalidInputError("load_initial must come before any commit or release")
        for j, u in enumerate(inputs):
            self._slots[j] = (self._vec(u), bool(certified), "initial")
        n = len(inputs)
        for i, (u, cert) in enumerate(backups):
            self._backups[n + i] = (self._vec(u), bool(cert))

    def commit(self, slot: int, u: object, *, certified: bool, at: float, deadline: float,
               backups: Sequence[tuple[object, bool]] = ()) -> bool:
        """Commit ``u`` to ``slot`` at time ``at``; refused when ``at > deadline``.

        ``backups`` are certified inputs for ``slot + 1, slot + 2, ...`` chained from this
        commit; they replace the older chain's backups for those slots. A refused commit's
        backups are dropped with it (they assumed ``u`` would be applied).

        Returns
        -------
        bool
            True when the commit was accepted (in time).
        """
        if slot < self._next:
            raise InvalidInputError(f"slot {slot} was already released")
        if slot in self._slots:
            raise InvalidInputError(f"slot {slot} is already committed")
        if at > deadline:
            return False
        self._slots[slot] = (self._vec(u), bool(certified), "committed")
        for i, (b, cert) in enumerate(backups, start=1):
            self._backups[slot + i] = (self._vec(b), bool(cert))
        return True

    def commit_validated(self, slot: int, u: FloatArray, *, certified: bool, at: float,
                         deadline: float) -> bool:
        """:meth:`commit` of an input already validated (a finite float64 ``(n_u,)`` array,
        copied), without backups: the fast stage's per-instant path."""
        if slot < self._next:
            raise InvalidInputError(f"slot {slot} was already released")
        if slot in self._slots:
            raise InvalidInputError(f"slot {slot} is already committed")
        if at > deadline:
            return False
        self._slots[slot] = (u.copy(), bool(certified), "committed")
        return True

    def uncommit(self, slot: int) -> None:
        """Remove the commit of ``slot`` (not released yet); nothing when it has none."""
        if slot < self._next:
            raise InvalidInputError(f"slot {slot} was already released")
        self._slots.pop(slot, None)

    def chain_backups(self, slot: int, backups: Sequence[tuple[object, bool]]) -> None:
        """Add the certified backups chained from the accepted commit of ``slot`` (for
        ``slot + 1, slot + 2, ...``; they replace the older chain's)."""
        if self._slots.get(slot, (None, None, ""))[2] != "committed":
            raise InvalidInputError(f"slot {slot} holds no accepted commit to chain from")
        for i, (b, cert) in enumerate(backups, start=1):
            self._backups[slot + i] = (self._vec(b), bool(cert))

    def planned(self, slot: int) -> FloatArray:
        """The input ``slot`` will release as things stand (committed, else backup, else the
        value held from the slot before)."""
        if slot < self._next:
            raise InvalidInputError(f"slot {slot} was already released")
        s = slot
        while s >= self._next:
            if s in self._slots:
                return self._slots[s][0].copy()
            if s in self._backups:
                return self._backups[s][0].copy()
            s -= 1
        if self._last is None:
            raise InvalidInputError(f"nothing committed or released before slot {slot}")
        return self._last.u.copy()

    def snapshot(self) -> tuple[object, ...]:
        """What the next :meth:`release` changes (for :meth:`restore`)."""
        k = self._next
        return (k, self._last, self._slots.get(k), self._backups.get(k))

    def restore(self, saved: tuple[object, ...]) -> None:
        """Undo the releases since :meth:`snapshot` was taken (at most one)."""
        k, last, slot, backup = saved
        assert isinstance(k, int)
        if self._next > k + 1:
            raise InvalidInputError("restore undoes one release only")
        self._next = k
        self._last = last  # type: ignore[assignment]
        if slot is not None:
            self._slots[k] = slot  # type: ignore[assignment]
        if backup is not None:
            self._backups[k] = backup  # type: ignore[assignment]

    def release(self, slot: int) -> Release:
        """Release ``slot`` (slots are released in order, one per sampling instant)."""
        if slot != self._next:
            raise InvalidInputError(f"slot {self._next} is next, not {slot}")
        if slot in self._slots:
            u, cert, source = self._slots.pop(slot)
            self._backups.pop(slot, None)
            rel = Release(slot, u, source, cert)
        elif slot in self._backups:
            u, cert = self._backups.pop(slot)
            rel = Release(slot, u, "backup", cert)
        elif self._last is not None:
            rel = Release(slot, self._last.u.copy(), "held", False)
        else:
            raise InvalidInputError(f"nothing to release in slot {slot}: call load_initial")
        self._next = slot + 1
        self._last = rel
        return rel
