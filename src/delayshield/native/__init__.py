"""The compiled artefact: a plain spec in, verified native code out.

* :mod:`~delayshield.native.spec`: :class:`FilterSpec` (the shield at one state) and
  :class:`StepSpec` (predictor, nominal controller, shield, Step 2), plain data;
* :mod:`~delayshield.native.sources`: C sources (CasADi's code generator plus a small
  handwritten runtime), :func:`export_c` for firmware;
* :mod:`~delayshield.native.cache`: the verified build cache (every component of the path
  checked, libraries hashed and loaded from the same checked descriptor, SHA-256
  manifests, atomic builds, a signature checked after loading; keyed before any code is
  generated);
* :mod:`~delayshield.native.caller`: thin callers with named output views.

It knows nothing of shields or controllers: :meth:`delayshield.shield.Shield.compile` and
:class:`delayshield.SafeController` hand it specs.
"""

from .cache import (
    CFLAGS,
    GIL_SERIALISES,
    NativeLibrary,
    build_library,
    cache_dir,
    find_compiler,
    load_library,
)
from .caller import (
    STATUS_BAD_NOMINAL,
    STATUS_BAD_STATE,
    STATUS_FALLBACK,
    STATUS_INFEASIBLE,
    STATUS_MODIFIED,
    STATUS_NOT_IN_SAFE_SET,
    STATUS_PASS,
    FilterCall,
    StepCall,
    build_or_fall_back,
)
from .sources import export_c, generate_sources, keyed_sources, signature_text, source_key, spec_key
from .spec import FilterSpec, ScalarSearchSpec, StepSpec

__all__ = [
    "CFLAGS",
    "GIL_SERIALISES",
    "STATUS_BAD_NOMINAL",
    "STATUS_BAD_STATE",
    "STATUS_FALLBACK",
    "STATUS_INFEASIBLE",
    "STATUS_MODIFIED",
    "STATUS_NOT_IN_SAFE_SET",
    "STATUS_PASS",
    "FilterCall",
    "FilterSpec",
    "NativeLibrary",
    "ScalarSearchSpec",
    "StepCall",
    "StepSpec",
    "build_library",
    "build_or_fall_back",
    "cache_dir",
    "export_c",
    "find_compiler",
    "generate_sources",
    "keyed_sources",
    "load_library",
    "signature_text",
    "source_key",
    "spec_key",
]
