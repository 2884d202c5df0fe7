"""delayshield.validation: the one integer and number check of the package (issue 18)."""

from __future__ import annotations

import numpy as np
import pytest

from delayshield.errors import InvalidInputError, InvalidTypeError, SizeLimitError
from delayshield.limits import allow_large
from delayshield.validation import as_int, as_number, as_seed


@pytest.mark.parametrize("value", ["3", None, True, 2.0, np.float64(2.0), 1j, [1]])
def test_as_int_wrong_types_are_type_errors(value):
    with pytest.raises(InvalidTypeError, match=r"^tau must be an integer, got ") as info:
        as_int(value, "tau")
    # both families catch it: the package's InvalidInputError and the built-in TypeError
    assert isinstance(info.value, TypeError) and isinstance(info.value, InvalidInputError)


def test_as_int_values_and_bounds():
    assert as_int(np.int64(5), "n") == 5 and type(as_int(np.int64(5), "n")) is int
    with pytest.raises(InvalidInputError, match="n must be a non-negative integer, got -1"):
        as_int(-1, "n")
    with pytest.raises(InvalidInputError, match="n must be a positive integer, got 0"):
        as_int(0, "n", minimum=1)
    with pytest.raises(InvalidInputError, match="n must be an integer >= 4, got 3"):
        as_int(3, "n", minimum=4)
    with pytest.raises(InvalidInputError, match="n must be an integer between 0 and 2, got 3"):
        as_int(3, "n", maximum=2)
    with pytest.raises(InvalidInputError) as info:
        as_int(-1, "n")
    assert not isinstance(info.value, TypeError)  # a bad value is a ValueError only
    with pytest.raises(SizeLimitError, match=r"--workers = 300 exceeds .*\(workers\); it would"
                                             r" take 300 processes"):
        as_int(300, "--workers", limit="workers", estimate=lambda n: f"{n} processes")
    with allow_large():
        assert as_int(300, "--workers", limit="workers") == 300


@pytest.mark.parametrize(("value", "kind"), [
    (True, InvalidTypeError), (None, InvalidTypeError), ("0.05", InvalidTypeError),
    (1j, InvalidTypeError), (float("nan"), InvalidInputError),
    (float("inf"), InvalidInputError), (0.0, InvalidInputError), (-1, InvalidInputError),
    (10**400, InvalidInputError)])
def test_as_number_refuses(value, kind):
    with pytest.raises(kind, match=r"^period "):
        as_number(value, "period", positive=True, unit=" seconds")


def test_as_number_accepts():
    assert as_number(np.float32(0.5), "p", maximum=1.0) == 0.5
    assert as_number(3, "p", minimum=0.0) == 3.0
    assert as_number(float("inf"), "timeout", minimum=0.0, allow_inf=True) == float("inf")
    with pytest.raises(InvalidInputError, match=r"p must be a number <= 1, got 2\.0"):
        as_number(2.0, "p", maximum=1.0)


def test_as_seed():
    assert as_seed(None) is None and as_seed(3) == 3
    with pytest.raises(InvalidTypeError, match="seed must be an integer, got 'x'"):
        as_seed("x")
