"""User callables across process boundaries: the standard pickle, else cloudpickle.

The process executor of the runtime and the sweep workers send the user's nominal,
class-K functions and scenario factories to other processes. The standard pickle sends
functions by reference (module and name), which fails for lambdas, closures and functions
defined in an interactive session; :func:`portable` wraps such an object so that it is
pickled by value with cloudpickle (a dependency of the package, and of Gymnasium and Dask)
only where the standard pickle fails. The receiving process unpickles the object itself,
not the wrapper, with the standard ``pickle.loads``.
"""

from __future__ import annotations

import pickle
from typing import Any

__all__ = ["portable"]


class _Portable:
    """Pickles as ``pickle.loads(payload)``: the standard pickle's bytes when they exist,
    else cloudpickle's (which ``pickle.loads`` reads, with cloudpickle installed)."""

    __slots__ = ("obj",)

    def __init__(self, obj: Any) -> None:
        self.obj = obj

    def __reduce__(self) -> tuple[Any, tuple[bytes]]:
        try:
            payload = pickle.dumps(self.obj, protocol=pickle.HIGHEST_PROTOCOL)
        except (pickle.PicklingError, TypeError, AttributeError):
            import cloudpickle

            payload = cloudpickle.dumps(self.obj, protocol=pickle.HIGHEST_PROTOCOL)
        return pickle.loads, (payload,)


def portable(obj: Any) -> Any:
    """``obj`` wrapped to pickle by value (cloudpickle) where the standard pickle fails.

    Examples
    --------
    >>> import pickle
    >>> from delayshield._portable import portable
    >>> gain = 3.0
    >>> f = pickle.loads(pickle.dumps(portable(lambda x: gain * x)))
    >>> f(2.0)
    6.0
    """
    return _Portable(obj)
