"""The compiled artefact: a plain spec in, verified native code out.

* :mod:`~delayshield.native.spec`: :class:`FilterSpec` (the shield at one state) and
  :class:`StepSpec` (predictor, nominal controller, shield, Step 2), plain data;
* :mod:`~delayshield.native.sources`: C sources (CasADi's code generator plus a small
  handwritten runtime in ``native/c/``: a capsule that owns all work memory, the filter,
  the solver parts, the step), :func:`export_c` for firmware;
* :mod:`~delayshield.native.status`: the status codes, one table for C and Python;
* :mod:`~delayshield.native.build`: compiler flags and the opt-in sanitizer build;
* :mod:`~delayshield.native.cache`: the verified build cache (every component of the path
  checked, libraries hashed and loaded from the same checked descriptor, SHA-256
  manifests, atomic builds, a signature checked after loading; keyed before any code is
  generated);
* :mod:`~delayshield.native.caller`: thin callers, a capsule each, with named output views;
* :mod:`~delayshield.native.fast_layout` and :mod:`~delayshield.native.fast`: the fast
  stage (``ds_fast_*``: actuator slots, proposal table, prediction, shield, backup chain)
  and the native real-time loop (``ds_loop_*``), their record layouts and callers.

It knows nothing of shields or controllers: :meth:`delayshield.shield.Shield.compile` and
:class:`delayshield.SafeController` hand it specs.
"""

from .build import MAX_CAPSULES, compile_flags, sanitizers
from .cache import (
    CFLAGS,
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
    NativeFunction,
    StepCall,
    build_or_fall_back,
)
from .fast import FastStageCall
from .fast_layout import FastSpec
from .sources import export_c, generate_sources, keyed_sources, signature_text, source_key, spec_key
from .spec import FilterSpec, ScalarSearchSpec, StepSpec
from .status import Status

__all__ = [
    "CFLAGS",
    "MAX_CAPSULES",
    "STATUS_BAD_NOMINAL",
    "STATUS_BAD_STATE",
    "STATUS_FALLBACK",
    "STATUS_INFEASIBLE",
    "STATUS_MODIFIED",
    "STATUS_NOT_IN_SAFE_SET",
    "STATUS_PASS",
    "FastSpec",
    "FastStageCall",
    "FilterCall",
    "FilterSpec",
    "NativeFunction",
    "NativeLibrary",
    "ScalarSearchSpec",
    "Status",
    "StepCall",
    "StepSpec",
    "build_library",
    "build_or_fall_back",
    "cache_dir",
    "compile_flags",
    "export_c",
    "find_compiler",
    "generate_sources",
    "keyed_sources",
    "load_library",
    "sanitizers",
    "signature_text",
    "source_key",
    "spec_key",
]
