"""Pick a libLLVM that Dr.Jit's LLVM backend can use, before ``drjit`` is imported.

Dr.Jit's LLVM backend ``dlopen``s a system libLLVM at import time. Without ``DRJIT_LIBLLVM_PATH`` it globs
``libLLVM*.so*`` and may pick an old one: libLLVM 14 is rejected (the LLVM backend is shut down) and
libLLVM 15/16 abort the whole process on the first kernel because they cannot select the ``fminimum``
intrinsic. libLLVM 17+ work (19 is what this project is tested with). :func:`select_libllvm` therefore

1. validates ``DRJIT_LIBLLVM_PATH`` if the user set it (exists, is an ELF library for this machine,
   LLVM major >= :data:`MIN_MAJOR`), or else
2. searches the usual library directories (plus ``LIGHTSLICE_LIBLLVM_SEARCH``, an ``os.pathsep``-separated
   list searched first), picks the newest usable major and exports ``DRJIT_LIBLLVM_PATH`` for Dr.Jit,

and raises :class:`LightsliceLLVMError` with a single-line, actionable message otherwise. This module must
not import ``drjit`` or ``mitsuba`` (that would load libLLVM before we choose it); it only reads file names
and a few bytes of ELF headers, never ``dlopen``s anything.
"""

from __future__ import annotations

import glob
import os
import re
import struct
import sys
import warnings
from collections.abc import Iterable, MutableMapping, Sequence

from lightslice_mi.errors import LightsliceError

__all__ = [
    "MIN_MAJOR",
    "LightsliceLLVMError",
    "find_libllvm_candidates",
    "llvm_major",
    "select_libllvm",
]

#: Oldest LLVM major that Dr.Jit 1.5's LLVM backend runs kernels with (14 is rejected, 15/16 abort).
MIN_MAJOR = 17
#: Version suggested in the install hint (Debian 12 backports / Ubuntu 24.04 ship it as ``libllvm19``).
RECOMMENDED_MAJOR = 19
ENV_PATH = "DRJIT_LIBLLVM_PATH"
ENV_SEARCH = "LIGHTSLICE_LIBLLVM_SEARCH"

_INSTALL_HINT = f"run `apt-get install -y libllvm{RECOMMENDED_MAJOR}`"

# Shared-library names that are the monolithic libLLVM (not libLLVMSupport.so & co. of split builds):
# libLLVM.so, libLLVM.so.19.1, libLLVM-19.so, libLLVM-14.so.1, libLLVM-14.0.6.so.1, libLLVM-17git.so
_LIB_NAME = re.compile(r"^libLLVM(?:-[0-9][0-9A-Za-z.]*)?\.so(?:\.[0-9][0-9A-Za-z.]*)?$")
_NAME_MAJOR = (re.compile(r"^libLLVM-([0-9]+)"), re.compile(r"^libLLVM\.so\.([0-9]+)"))
_VERDEF_MAJOR = re.compile(r"^LLVM_([0-9]+)")

_SHT_GNU_VERDEF = 0x6FFFFFFD
_MAX_SECTIONS = 65535
_MAX_VERDEFS = 4096


class LightsliceLLVMError(LightsliceError, ImportError):
    """No libLLVM usable by Dr.Jit was found (raised at ``import lightslice_mi``)."""


# --------------------------------------------------------------------------------------------------
# Version detection
# --------------------------------------------------------------------------------------------------


def _major_from_name(name: str) -> int | None:
    """LLVM major from a file name or soname such as ``libLLVM-14.so.1`` or ``libLLVM.so.19.1``."""
    base = os.path.basename(name)
    for pattern in _NAME_MAJOR:
        m = pattern.match(base)
        if m:
            return int(m.group(1))
    return None


def _read_elf_header(f) -> tuple[str, int, int, int, int, int] | None:
    """(endianness, class, e_machine, e_shoff, e_shentsize, e_shnum) or None if not an ELF file."""
    ident = f.read(64)
    if len(ident) < 52 or ident[:4] != b"\x7fELF" or ident[4] not in (1, 2) or ident[5] not in (1, 2):
        return None
    end = "<" if ident[5] == 1 else ">"
    (machine,) = struct.unpack_from(end + "H", ident, 0x12)
    if ident[4] == 2:  # ELF64
        if len(ident) < 64:
            return None
        (shoff,) = struct.unpack_from(end + "Q", ident, 0x28)
        shentsize, shnum = struct.unpack_from(end + "HH", ident, 0x3A)
    else:  # ELF32
        (shoff,) = struct.unpack_from(end + "I", ident, 0x20)
        shentsize, shnum = struct.unpack_from(end + "HH", ident, 0x2E)
    return end, ident[4], machine, shoff, shentsize, shnum


def _elf_identity(path: str) -> tuple[int, int] | None:
    """(ELF class, e_machine) of ``path``, or None if it is not a readable ELF file."""
    try:
        with open(path, "rb") as f:
            hdr = _read_elf_header(f)
    except OSError:
        return None
    return None if hdr is None else (hdr[1], hdr[2])


def _elf_version_names(path: str) -> list[str]:
    """Names in the ELF ``.gnu.version_d`` section (the soname and e.g. ``LLVM_19.1``).

    A cheap scan: reads the ELF header, the section header table and the (tiny) verdef section plus the
    string entries it references -- a few KiB of a ~130 MB library. Returns [] when anything is missing.
    """
    try:
        with open(path, "rb") as f:
            hdr = _read_elf_header(f)
            if hdr is None:
                return []
            end, cls, _machine, shoff, shentsize, shnum = hdr
            if shoff == 0 or shnum == 0 or shnum > _MAX_SECTIONS:
                return []
            fmt = end + ("IIQQQQIIQQ" if cls == 2 else "IIIIIIIIII")
            if shentsize < struct.calcsize(fmt):
                return []
            f.seek(shoff)
            table = f.read(shentsize * shnum)
            if len(table) < shentsize * shnum:
                return []
            # (sh_type, sh_offset, sh_size, sh_link, sh_info) of every section
            sections = []
            for i in range(shnum):
                fields = struct.unpack_from(fmt, table, i * shentsize)
                sections.append((fields[1], fields[4], fields[5], fields[6], fields[7]))
            verdef = next((s for s in sections if s[0] == _SHT_GNU_VERDEF), None)
            if verdef is None or verdef[3] >= len(sections):
                return []
            _type, off, size, link, count = verdef
            str_off, str_size = sections[link][1], sections[link][2]
            f.seek(off)
            data = f.read(min(size, 1 << 20))
            names: list[str] = []
            pos = 0
            for _ in range(min(count or _MAX_VERDEFS, _MAX_VERDEFS)):
                if pos + 20 > len(data):
                    break
                _ver, _flags, _ndx, cnt, _hash, aux, nxt = struct.unpack_from(end + "HHHHIII", data, pos)
                if cnt and pos + aux + 8 <= len(data):
                    (name_off,) = struct.unpack_from(end + "I", data, pos + aux)
                    if name_off < str_size:
                        f.seek(str_off + name_off)
                        raw = f.read(256).split(b"\0", 1)[0]
                        names.append(raw.decode("ascii", "replace"))
                if nxt == 0:
                    break
                pos += nxt
            return names
    except (OSError, struct.error):
        return []


def llvm_major(path: str) -> int | None:
    """LLVM major version of the library at ``path``, or None if it cannot be told.

    Tried in order: the file name (``libLLVM-19.so``, ``libLLVM.so.19.1``, ``libLLVM-14.so.1``); the
    name of the file it resolves to (``libLLVM.so`` is usually a symlink); the ELF version definitions
    (``LLVM_<major>`` or the soname), which also covers files with arbitrary names.
    """
    major = _major_from_name(path)
    if major is None:
        major = _major_from_name(os.path.realpath(path))
    if major is None:
        for name in _elf_version_names(path):
            m = _VERDEF_MAJOR.match(name)
            major = int(m.group(1)) if m else _major_from_name(name)
            if major is not None:
                break
    return major


# --------------------------------------------------------------------------------------------------
# Search
# --------------------------------------------------------------------------------------------------


def _host_identity() -> tuple[int, int] | None:
    """(ELF class, e_machine) of the running interpreter, to skip e.g. aarch64 libraries on x86-64."""
    for exe in ("/proc/self/exe", sys.executable):
        ident = _elf_identity(os.path.realpath(exe)) if exe else None
        if ident is not None:
            return ident
    return None


def _default_search_dirs(environ: MutableMapping[str, str]) -> list[str]:
    extra = [d for d in environ.get(ENV_SEARCH, "").split(os.pathsep) if d]
    llvm_dirs = sorted(glob.glob("/usr/lib/llvm-*/lib"), reverse=True)
    return [
        *extra,
        "/usr/lib/x86_64-linux-gnu",
        "/usr/lib/aarch64-linux-gnu",
        *llvm_dirs,
        "/usr/lib64",
        "/usr/lib",
        "/usr/local/lib",
    ]


def find_libllvm_candidates(dirs: Iterable[str]) -> list[tuple[int | None, str]]:
    """All monolithic libLLVM shared libraries in ``dirs`` as ``(major or None, real path)``.

    Symlinks are resolved and duplicates dropped (``/usr/lib/llvm-19/lib/libLLVM.so`` and
    ``/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1`` are one library). Order: search order of ``dirs``.
    """
    seen: set[str] = set()
    found: list[tuple[int | None, str]] = []
    for d in dirs:
        try:
            names = sorted(os.listdir(d))
        except OSError:
            continue
        for name in names:
            if not _LIB_NAME.match(name):
                continue
            path = os.path.join(d, name)
            real = os.path.realpath(path)
            if real in seen or not os.path.isfile(real):
                continue
            seen.add(real)
            found.append((llvm_major(path), real))
    return found


def _usable(path: str, host: tuple[int, int] | None) -> bool:
    """An ELF file for this machine (a non-ELF or foreign-arch file would fail Dr.Jit's dlopen)."""
    ident = _elf_identity(path)
    return ident is not None and (host is None or ident == host)


def _best(candidates: Sequence[tuple[int | None, str]], host: tuple[int, int] | None) -> str | None:
    good = [(m, p) for m, p in candidates if m is not None and m >= MIN_MAJOR and _usable(p, host)]
    if not good:
        return None
    top = max(m for m, _ in good)
    return next(p for m, p in good if m == top)  # newest major, first in search order


def _versions_text(candidates: Sequence[tuple[int | None, str]]) -> str:
    majors = sorted({m for m, _ in candidates if m is not None})
    text = ", ".join(str(m) for m in majors)
    if any(m is None for m, _ in candidates):
        text = f"{text}, unknown" if text else "unknown"
    return f"found libLLVM {text}" if text else "found no libLLVM"


def _check_explicit(path: str, host: tuple[int, int] | None) -> str | None:
    """Why ``DRJIT_LIBLLVM_PATH=path`` is unusable, or None if it is fine."""
    if not os.path.isfile(path):
        return "does not exist" if not os.path.exists(path) else "is not a file"
    if _elf_identity(path) is None:
        return "is not an ELF shared library"
    if not _usable(path, host):
        return "is a library for another CPU architecture"
    major = llvm_major(path)
    if major is None:
        return "is not recognisable as libLLVM (no version in its name or ELF version definitions)"
    if major < MIN_MAJOR:
        return f"is libLLVM {major}; Dr.Jit needs >= {MIN_MAJOR} (older versions abort on the first kernel)"
    return None


def _loaded_libllvm() -> str | None:
    """Path of the libLLVM already mapped into this process (Linux), if any."""
    try:
        with open("/proc/self/maps") as f:
            for line in f:
                parts = line.split()
                if len(parts) >= 6 and _LIB_NAME.match(os.path.basename(parts[-1])):
                    return parts[-1]
    except OSError:
        pass
    return None


def _warn_already_imported(environ: MutableMapping[str, str], host: tuple[int, int] | None) -> str:
    """``drjit`` is already imported: its libLLVM is chosen; only check it and explain."""
    loaded = _loaded_libllvm()
    if loaded is not None:
        major = llvm_major(loaded)
        if major is not None and major >= MIN_MAJOR:
            return loaded
        what = f"loaded libLLVM {major if major is not None else '(unknown version)'} ({loaded})"
    else:
        env = environ.get(ENV_PATH, "")
        if env and _check_explicit(env, host) is None:
            return env
        what = "has no usable libLLVM loaded"
    best = _best(find_libllvm_candidates(_default_search_dirs(environ)), host)
    fix = f"{ENV_PATH}={best}" if best else f"{ENV_PATH} to a libLLVM >= {MIN_MAJOR} ({_INSTALL_HINT})"
    warnings.warn(
        f"lightslice_mi: drjit was imported before lightslice_mi and {what}; Dr.Jit's LLVM backend needs "
        f"libLLVM >= {MIN_MAJOR} and may abort on the first kernel. Restart Python and import lightslice_mi "
        f"first, or set {fix} before starting Python.",
        RuntimeWarning,
        stacklevel=3,
    )
    return loaded or environ.get(ENV_PATH, "")


def _drjit_imported() -> bool:
    """Whether Dr.Jit is already imported (then its libLLVM is loaded and can no longer be chosen)."""
    return "drjit" in sys.modules


def select_libllvm(
    *,
    search_dirs: Sequence[str] | None = None,
    environ: MutableMapping[str, str] | None = None,
) -> str:
    """Choose the libLLVM for Dr.Jit and export it as ``DRJIT_LIBLLVM_PATH``; return its path.

    Must run before ``import drjit``. ``search_dirs`` replaces the default search list (tests);
    ``environ`` defaults to ``os.environ`` (writing to it is what makes Dr.Jit's ``getenv`` see the choice).
    Raises :class:`LightsliceLLVMError` if ``DRJIT_LIBLLVM_PATH`` is set to an unusable library or if no
    libLLVM >= :data:`MIN_MAJOR` is found. If ``drjit`` is already imported, only warns (returns the
    library in use, or ``""`` when unknown). On non-Linux systems without the variable, returns ``""`` and
    leaves the choice to Dr.Jit.
    """
    env = os.environ if environ is None else environ
    host = _host_identity()
    if _drjit_imported():
        return _warn_already_imported(env, host)

    explicit = env.get(ENV_PATH, "")
    if explicit:
        problem = _check_explicit(explicit, host)
        if problem is None:
            return explicit
        dirs = _default_search_dirs(env) if search_dirs is None else search_dirs
        best = _best(find_libllvm_candidates(dirs), host)
        fix = f"set {ENV_PATH}={best} or unset it" if best else f"{_INSTALL_HINT} and unset {ENV_PATH}"
        raise LightsliceLLVMError(f"lightslice_mi: {ENV_PATH}={explicit} {problem}: {fix}")

    if search_dirs is None and not sys.platform.startswith("linux"):
        return ""  # Dr.Jit's own search knows e.g. Homebrew's locations on macOS
    dirs = _default_search_dirs(env) if search_dirs is None else search_dirs
    candidates = find_libllvm_candidates(dirs)
    best = _best(candidates, host)
    if best is None:
        raise LightsliceLLVMError(
            f"lightslice_mi: no working libLLVM found ({_versions_text(candidates)}; Dr.Jit needs "
            f">= {MIN_MAJOR}): {_INSTALL_HINT} or set {ENV_PATH}"
        )
    env[ENV_PATH] = best
    return best
