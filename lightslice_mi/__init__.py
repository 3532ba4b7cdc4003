"""lightslice-mi: many-lights rendering (LightSlice, MRCS, lightcuts, brute-force VPLs) for Mitsuba 3.

Importing the package

1. selects a libLLVM that Dr.Jit's LLVM backend can run (before ``drjit`` is imported), or stops with
   one line naming the package to install;
2. selects the ``llvm_ad_rgb`` variant if none is set;
3. registers the integrators ``lightslice``, ``mrcs``, ``lightcuts`` and ``vpl`` for the current variant.

Call :func:`register` again after ``mi.set_variant(...)``.
"""

from __future__ import annotations

import importlib

from lightslice_mi.backend.llvm import LightsliceLLVMError, select_libllvm

try:
    select_libllvm()
except LightsliceLLVMError as _exc:
    # Stop with the one actionable line instead of a traceback (or, worse, an LLVM abort later).
    raise SystemExit(str(_exc)) from None

import mitsuba as mi  # noqa: E402

from .errors import LightsliceError  # noqa: E402

__version__ = "0.1.0"

#: Integrator plugins of this package: XML name -> module under ``lightslice_mi.integrators``.
INTEGRATORS = {
    "vpl": "vpl",
    "lightslice": "lightslice",
    "mrcs": "mrcs",
    "lightcuts": "lightcuts",
}

DEFAULT_VARIANT = "llvm_ad_rgb"
_registered_variant: str | None = None


def check_variant(variant: str | None = None) -> str:
    """Raise :class:`LightsliceError` unless ``variant`` (default: current) is a supported JIT variant.

    Supported: ``llvm_ad_rgb`` and ``cuda_ad_rgb`` (one code path), and their ``_mono`` twins.
    """
    variant = variant or mi.variant()
    ok = variant is not None and variant.split("_")[0] in ("llvm", "cuda") and (
        variant.endswith("_rgb") or variant.endswith("_mono"))
    if not ok:
        raise LightsliceError(
            f"lightslice_mi: unsupported Mitsuba variant {variant!r}: use llvm_ad_rgb or cuda_ad_rgb "
            "(or their _mono versions); scalar, spectral and polarized variants are not supported")
    return variant


def register() -> list[str]:
    """(Re-)register every integrator of the package for the current Mitsuba variant."""
    global _registered_variant
    variant = check_variant()
    names = []
    # The plugin classes derive from the variant's C++ base class: re-execute their modules so that
    # they bind to the current variant (registration happens at the end of each module).
    base = importlib.import_module(".integrators.base", __name__)
    if _registered_variant is not None:
        importlib.reload(base)
    for name, module in INTEGRATORS.items():
        mod = importlib.import_module(f".integrators.{module}", __name__)
        if _registered_variant is not None:
            importlib.reload(mod)
        names.append(name)
    _registered_variant = variant
    return names


if mi.variant() is None:
    mi.set_variant(DEFAULT_VARIANT)
register()

__all__ = ["LightsliceError", "register", "check_variant", "INTEGRATORS", "__version__"]
