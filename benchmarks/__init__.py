"""Benchmarks of lightslice-mi: ``python -m benchmarks.<name>``; results go to ``benchmarks/results/``."""

# Imported before any benchmark module imports drjit: lightslice_mi selects a working libLLVM
# (DRJIT_LIBLLVM_PATH) first, so `python -m benchmarks.<script>` never hits Debian's aborting LLVM 14-16.
import lightslice_mi  # noqa: F401, E402
