"""The argument checks every module uses: integers, numbers (one place, one message form).

Every public function that takes a count, a delay, a size or a number of seconds validates it
with :func:`as_int` or :func:`as_number`, so the same mistake gets the same answer
everywhere: a wrong *type* (a string, ``None``, a boolean, a float where a count is meant)
raises :class:`~delayshield.errors.InvalidTypeError` (a ``TypeError``), a wrong *value* (negative,
zero, NaN, infinite, above a size limit) :class:`~delayshield.errors.InvalidInputError` (a
``ValueError``), both naming the argument and saying what was expected and what was received
(the split of Gymnasium's ``TimeLimit``).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable
from typing import Any

from .errors import InvalidInputError, InvalidTypeError
from .limits import LIMITS, check_size, large_allowed

__all__ = ["as_int", "as_number", "as_seed"]


def as_int(value: Any, name: str, *, minimum: int = 0, maximum: int | None = None,
           limit: str | None = None,
           estimate: Callable[[int], str] | None = None) -> int:
    """``value`` as a Python ``int`` ``>= minimum``, or the package's error naming ``name``.

    Floats such as ``2.0`` are refused on purpose (a delay counts whole sampling periods, a
    count whole items), and so are booleans (``True`` is not 1 step).

    Parameters
    ----------
    value : object
        The argument.
    name : str
        Its name in the messages (``"tau"``, ``"steps"``, ``"--workers"``).
    minimum : int
        The smallest accepted value (0: non-negative, 1: positive).
    maximum : int, optional
        The largest accepted value (a hard bound of the quantity, not a size limit).
    limit : str, optional
        A key of :data:`delayshield.limits.LIMITS` (``"delay"``, ``"steps"``,
        ``"workers"``, ...): the value is also checked against that documented size limit
        (skipped inside :func:`delayshield.limits.allow_large`).
    estimate : callable, optional
        ``estimate(value) -> str``: what the request would cost, for the size-limit message
        (e.g. ``"about 8.0 GB of trajectory arrays"``); called only when the limit is hit.

    Returns
    -------
    int

    Raises
    ------
    InvalidTypeError
        Not an integer (``None``, strings, booleans and floats included).
    InvalidInputError
        Below ``minimum`` or above ``maximum``.
    SizeLimitError
        Above the limit ``limit`` outside :func:`~delayshield.limits.allow_large`.

    Examples
    --------
    >>> from delayshield.validation import as_int
    >>> as_int(3, "tau", limit="delay")
    3
    >>> as_int("3", "tau")
    Traceback (most recent call last):
    ...
    delayshield.errors.InvalidTypeError: tau must be an integer, got '3' (str)
    >>> as_int(0, "workers", minimum=1)
    Traceback (most recent call last):
    ...
    delayshield.errors.InvalidInputError: workers must be a positive integer, got 0
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise InvalidTypeError(f"{name} must be an integer, got {value!r} "
                               f"({type(value).__name__})")
    value = int(value)
    if value < minimum or (maximum is not None and value > maximum):
        if maximum is not None:
            bound = f"between {minimum} and {maximum}"
        elif minimum == 0:
            bound = "a non-negative integer"
        elif minimum == 1:
            bound = "a positive integer"
        else:
            bound = f"an integer >= {minimum}"
        what = bound if maximum is None else f"an integer {bound}"
        raise InvalidInputError(f"{name} must be {what}, got {value}")
    if limit is not None and value > LIMITS[limit] and not large_allowed():
        check_size(limit, value, what=name, estimate=None if estimate is None
                   else estimate(value))
    return value


def as_number(value: Any, name: str, *, minimum: float | None = None,
              positive: bool = False, maximum: float | None = None,
              allow_inf: bool = False, unit: str = "") -> float:
    """``value`` as a finite Python ``float``, or the package's error naming ``name``.

    Parameters
    ----------
    value : object
        The argument: an ``int``, ``float`` or any real number (NumPy scalars included).
    name : str
        Its name in the messages.
    minimum : float, optional
        The smallest accepted value.
    positive : bool
        Refuse zero and negative values.
    maximum : float, optional
        The largest accepted value.
    allow_inf : bool
        Accept ``+inf`` (e.g. a timeout of "never"); NaN is always refused.
    unit : str
        Added to the messages (``" seconds"``).

    Returns
    -------
    float

    Raises
    ------
    InvalidTypeError
        Not a real number (``None``, strings, booleans, complex numbers included).
    InvalidInputError
        NaN, infinite (unless ``allow_inf``), or out of range.

    Examples
    --------
    >>> from delayshield.validation import as_number
    >>> as_number(0.05, "period", positive=True)
    0.05
    >>> as_number(True, "period", positive=True)
    Traceback (most recent call last):
    ...
    delayshield.errors.InvalidTypeError: period must be a number, got True (bool)
    >>> as_number(float("nan"), "period", positive=True,
    ...           unit=" seconds")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    delayshield.errors.InvalidInputError: period must be a finite positive number of ...
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InvalidTypeError(f"{name} must be a number, got {value!r} "
                               f"({type(value).__name__})")
    try:
        v = float(value)
    except (OverflowError, ValueError):  # an integer too large for a float
        raise InvalidInputError(f"{name} is too large, got {value!r}") from None
    kind = "positive " if positive else ("non-negative " if minimum == 0 else "")
    of_unit = f" of{unit}" if unit else ""
    if math.isnan(v) or (math.isinf(v) and not (allow_inf and v > 0)):
        raise InvalidInputError(f"{name} must be a finite {kind}number{of_unit}, got {v!r}")
    if positive and v <= 0:
        raise InvalidInputError(f"{name} must be a positive number{of_unit}, got {v!r}")
    if minimum is not None and v < minimum:
        raise InvalidInputError(f"{name} must be a number >= {minimum:g}{unit}, got {v!r}")
    if maximum is not None and v > maximum:
        raise InvalidInputError(f"{name} must be a number <= {maximum:g}{unit}, got {v!r}")
    return v


def as_seed(value: Any, name: str = "seed") -> int | None:
    """A random seed: None (fresh entropy) or a non-negative integer, else the package's error.

    Examples
    --------
    >>> from delayshield.validation import as_seed
    >>> as_seed(7), as_seed(None)
    (7, None)
    >>> as_seed("x")
    Traceback (most recent call last):
    ...
    delayshield.errors.InvalidTypeError: seed must be an integer, got 'x' (str)
    """
    return None if value is None else as_int(value, name)
