"""libLLVM selection (lightslice_mi/backend/llvm.py), tested without importing drjit.

``lightslice_mi.backend.llvm`` is loaded under a stub ``lightslice_mi`` package so that the real
``lightslice_mi/__init__.py`` (which imports drjit) does not run. Most tests use fake files in temporary
directories; tests that need the machine's real libLLVM 14 / 19 skip when those are not installed.
"""

from __future__ import annotations

import os
import shutil
import struct
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LIB14 = Path("/usr/lib/x86_64-linux-gnu/libLLVM-14.so.1")
LIB19 = Path("/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1")

# Loads backend/llvm.py without running lightslice_mi/__init__.py; then runs the test's code.
_PRELUDE = textwrap.dedent(
    f"""
    import os, sys, types
    pkg = types.ModuleType("lightslice_mi")
    pkg.__path__ = [{str(ROOT / "lightslice_mi")!r}]
    sys.modules["lightslice_mi"] = pkg
    from lightslice_mi.backend.llvm import select_libllvm
    """
)


@pytest.fixture(scope="module")
def llvm():
    """The backend.llvm module, imported under a stub package; sys.modules restored afterwards."""
    saved = {k: v for k, v in sys.modules.items() if k == "lightslice_mi" or k.startswith("lightslice_mi.")}
    for k in saved:
        del sys.modules[k]
    pkg = types.ModuleType("lightslice_mi")
    pkg.__path__ = [str(ROOT / "lightslice_mi")]
    sys.modules["lightslice_mi"] = pkg
    try:
        import lightslice_mi.backend.llvm as mod

        # other test modules import drjit into this process; these tests exercise the normal path
        mod._drjit_imported = lambda: False
        yield mod
    finally:
        for k in [k for k in sys.modules if k == "lightslice_mi" or k.startswith("lightslice_mi.")]:
            del sys.modules[k]
        sys.modules.update(saved)


def _host_header() -> bytes:
    """The first 20 bytes (e_ident, e_type, e_machine) of this interpreter's ELF header."""
    with open(os.path.realpath(sys.executable), "rb") as f:
        head = f.read(20)
    if head[:4] != b"\x7fELF":
        pytest.skip("interpreter is not an ELF binary")
    return head


def fake_elf(path: Path, verdef_names: list[str] | None = None) -> Path:
    """Write a minimal little/big-endian ELF file matching this interpreter's class and machine.

    With ``verdef_names`` it gets a .dynstr and a .gnu.version_d section naming them, like the
    ``libLLVM.so.19.1`` / ``LLVM_19.1`` definitions of a real libLLVM.
    """
    head = _host_header()
    cls, end = head[4], "<" if head[5] == 1 else ">"
    is64 = cls == 2
    ehsize, shentsize = (64, 64) if is64 else (52, 40)
    body = bytearray()
    sections = [(0, 0, 0, 0, 0)]  # (type, offset, size, link, info)
    if verdef_names:
        strtab = b"\0" + b"".join(n.encode() + b"\0" for n in verdef_names)
        offsets = []
        pos = 1
        for n in verdef_names:
            offsets.append(pos)
            pos += len(n) + 1
        str_off = ehsize + len(body)
        body += strtab
        while (ehsize + len(body)) % 8:
            body += b"\0"
        vd_off = ehsize + len(body)
        vd = bytearray()
        for i, name_off in enumerate(offsets):
            nxt = 28 if i + 1 < len(offsets) else 0
            vd += struct.pack(end + "HHHHIII", 1, 1 if i == 0 else 0, i + 1, 1, 0, 20, nxt)
            vd += struct.pack(end + "II", name_off, 0)
        body += vd
        sections += [(3, str_off, len(strtab), 0, 0), (0x6FFFFFFD, vd_off, len(vd), 1, len(offsets))]
    while (ehsize + len(body)) % 8:
        body += b"\0"
    shoff = ehsize + len(body)
    shdrs = b""
    for typ, off, size, link, info in sections:
        if is64:
            shdrs += struct.pack(end + "IIQQQQIIQQ", 0, typ, 0, 0, off, size, link, info, 1, 0)
        else:
            shdrs += struct.pack(end + "IIIIIIIIII", 0, typ, 0, 0, off, size, link, info, 1, 0)
    if is64:
        rest = struct.pack(end + "IQQQIHHHHHH", 1, 0, 0, shoff, 0, ehsize, 0, 0, shentsize, len(sections), 0)
    else:
        rest = struct.pack(end + "IIIIIHHHHHH", 1, 0, 0, shoff, 0, ehsize, 0, 0, shentsize, len(sections), 0)
    header = head[:16] + struct.pack(end + "HH", 3, struct.unpack_from(end + "H", head, 18)[0]) + rest
    assert len(header) == ehsize
    path.write_bytes(header + bytes(body) + shdrs)
    return path


def _run(code: str, env_updates: dict[str, str | None]) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    for k, v in env_updates.items():
        if v is None:
            env.pop(k, None)
        else:
            env[k] = v
    return subprocess.run(
        [sys.executable, "-c", _PRELUDE + textwrap.dedent(code)],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        cwd=str(ROOT),
    )


# ------------------------------------------------------------------------------------------------ names


@pytest.mark.parametrize(
    "name, major",
    [
        ("libLLVM-19.so", 19),
        ("libLLVM.so.19.1", 19),
        ("libLLVM-14.so.1", 14),
        ("libLLVM-14.0.6.so.1", 14),
        ("libLLVM.so.18", 18),
        ("libLLVM-17git.so", 17),
    ],
)
def test_major_from_file_name(llvm, tmp_path, name, major):
    p = tmp_path / name
    p.write_bytes(b"not an ELF file")
    assert llvm.llvm_major(str(p)) == major


def test_major_from_symlink_target(llvm, tmp_path):
    target = tmp_path / "libLLVM-18.so.1"
    target.write_bytes(b"x")
    link = tmp_path / "libLLVM.so"
    link.symlink_to(target.name)
    assert llvm.llvm_major(str(link)) == 18


def test_major_from_elf_version_definitions(llvm, tmp_path):
    p = fake_elf(tmp_path / "custom-name.so", ["libLLVM.so.21.1", "LLVM_21.1"])
    assert llvm.llvm_major(str(p)) == 21
    q = fake_elf(tmp_path / "other.so", ["libLLVM-16.so.1"])  # soname only
    assert llvm.llvm_major(str(q)) == 16
    assert llvm.llvm_major(str(fake_elf(tmp_path / "anon.so"))) is None


@pytest.mark.skipif(not LIB19.is_file(), reason="libLLVM 19 not installed")
def test_major_of_real_library_via_elf(llvm):
    assert "LLVM_19.1" in llvm._elf_version_names(str(LIB19))


def test_split_component_libraries_are_ignored(llvm, tmp_path):
    (tmp_path / "libLLVMSupport.so.19").write_bytes(b"x")
    (tmp_path / "libLLVMCore.a").write_bytes(b"x")
    assert llvm.find_libllvm_candidates([str(tmp_path)]) == []


# ------------------------------------------------------------------------------------------------ search


def test_search_picks_newest_working_and_sets_env(llvm, tmp_path):
    d1, d2 = tmp_path / "a", tmp_path / "b"
    d1.mkdir()
    d2.mkdir()
    fake_elf(d1 / "libLLVM-15.so.1")
    fake_elf(d1 / "libLLVM-17.so.1")
    fake_elf(d2 / "libLLVM.so.19.1")
    (d2 / "libLLVM-19.so").symlink_to("libLLVM.so.19.1")
    (d2 / "libLLVM-20.so").write_bytes(b"not ELF: Dr.Jit could not load it")
    env: dict[str, str] = {}
    chosen = llvm.select_libllvm(search_dirs=[str(d1), str(d2)], environ=env)
    assert chosen == str(d2 / "libLLVM.so.19.1")
    assert env["DRJIT_LIBLLVM_PATH"] == chosen


def test_search_only_old_versions_raises_clear_error(llvm, tmp_path):
    fake_elf(tmp_path / "libLLVM-15.so.1")
    fake_elf(tmp_path / "libLLVM-14.so.1")
    env: dict[str, str] = {}
    with pytest.raises(llvm.LightsliceLLVMError) as info:
        llvm.select_libllvm(search_dirs=[str(tmp_path)], environ=env)
    msg = str(info.value)
    assert "\n" not in msg
    assert "found libLLVM 14, 15" in msg and ">= 17" in msg and "apt-get install -y libllvm19" in msg
    assert "DRJIT_LIBLLVM_PATH" not in env
    assert isinstance(info.value, ValueError) and isinstance(info.value, ImportError)


def test_search_nothing_found(llvm, tmp_path):
    with pytest.raises(llvm.LightsliceLLVMError, match="found no libLLVM"):
        llvm.select_libllvm(search_dirs=[str(tmp_path / "missing")], environ={})


def test_extra_search_dirs_come_first(llvm, tmp_path):
    dirs = llvm._default_search_dirs({"LIGHTSLICE_LIBLLVM_SEARCH": f"{tmp_path}{os.pathsep}/opt/x"})
    assert dirs[:2] == [str(tmp_path), "/opt/x"] and "/usr/lib/x86_64-linux-gnu" in dirs


# ------------------------------------------------------------------------------------------------ explicit


def test_explicit_good_path_is_kept(llvm, tmp_path):
    lib = str(fake_elf(tmp_path / "libLLVM-18.so"))
    env = {"DRJIT_LIBLLVM_PATH": lib}
    assert llvm.select_libllvm(search_dirs=[], environ=env) == lib
    assert env["DRJIT_LIBLLVM_PATH"] == lib


@pytest.mark.parametrize(
    "make, expect",
    [
        (lambda d: fake_elf(d / "libLLVM-16.so"), "is libLLVM 16; Dr.Jit needs >= 17"),
        (lambda d: d / "libLLVM-19.so", "does not exist"),
        (lambda d: (d / "libLLVM-19.so").write_text("text") and d / "libLLVM-19.so", "not an ELF"),
        (lambda d: fake_elf(d / "mystery.so"), "not recognisable as libLLVM"),
    ],
)
def test_explicit_bad_path_raises(llvm, tmp_path, make, expect):
    lib = make(tmp_path)
    good = tmp_path / "good"
    good.mkdir()
    fake_elf(good / "libLLVM-19.so")
    with pytest.raises(llvm.LightsliceLLVMError) as info:
        llvm.select_libllvm(search_dirs=[str(good)], environ={"DRJIT_LIBLLVM_PATH": str(lib)})
    msg = str(info.value)
    assert expect in msg and str(lib) in msg and "\n" not in msg
    assert f"DRJIT_LIBLLVM_PATH={good / 'libLLVM-19.so'}" in msg  # suggests the good one


# ------------------------------------------------------------------------------------------------ processes


def test_subprocess_fake_dir_with_only_15(tmp_path):
    fake_elf(tmp_path / "libLLVM-15.so.1")
    r = _run(
        f"select_libllvm(search_dirs=[{str(tmp_path)!r}])",
        {"DRJIT_LIBLLVM_PATH": None},
    )
    assert r.returncode != 0
    assert "no working libLLVM found (found libLLVM 15; Dr.Jit needs >= 17)" in r.stderr
    assert "LLVM ERROR" not in r.stdout + r.stderr


@pytest.mark.skipif(not LIB14.is_file(), reason="libLLVM 14 not installed")
def test_subprocess_env_pointing_at_14_fails_cleanly():
    r = _run("select_libllvm()", {"DRJIT_LIBLLVM_PATH": str(LIB14)})
    assert r.returncode != 0
    assert f"DRJIT_LIBLLVM_PATH={LIB14} is libLLVM 14" in r.stderr
    assert "LLVM ERROR" not in r.stdout + r.stderr


@pytest.mark.skipif(not LIB19.is_file(), reason="libLLVM 19 not installed")
def test_subprocess_env_pointing_at_19_succeeds():
    r = _run("print(select_libllvm())", {"DRJIT_LIBLLVM_PATH": str(LIB19)})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == str(LIB19)


@pytest.mark.skipif(not LIB19.is_file(), reason="libLLVM 19 not installed")
def test_subprocess_system_search_finds_19():
    r = _run(
        "p = select_libllvm(); assert os.environ['DRJIT_LIBLLVM_PATH'] == p; print(p)",
        {"DRJIT_LIBLLVM_PATH": None, "LIGHTSLICE_LIBLLVM_SEARCH": None},
    )
    assert r.returncode == 0, r.stderr
    major = int(r.stdout.strip().rsplit("libLLVM", 1)[1].lstrip("-.so").split(".")[0])
    assert major >= 17


@pytest.mark.skipif(not LIB19.is_file(), reason="libLLVM 19 not installed")
def test_subprocess_chosen_library_runs_a_kernel():
    """End to end: the library chosen by the search lets Dr.Jit compile and run an LLVM kernel."""
    pytest.importorskip("drjit")
    code = """
        select_libllvm()
        import drjit as dr
        from drjit.llvm import Float
        x = dr.minimum(Float(1, 5, 3), Float(2, 2, 2)) + 1
        print(x.numpy().tolist())
    """
    r = _run(code, {"DRJIT_LIBLLVM_PATH": None, "LIGHTSLICE_LIBLLVM_SEARCH": None})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().endswith("[2.0, 3.0, 3.0]")
    assert "LLVM ERROR" not in r.stderr


@pytest.mark.skipif(not LIB14.is_file(), reason="libLLVM 14 not installed")
def test_already_imported_drjit_warns(tmp_path):
    """If drjit was imported first with a bad libLLVM, selection cannot help: it warns and explains."""
    pytest.importorskip("drjit")
    code = """
        import warnings
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            select_libllvm()
        print("WARN:", " ".join(str(x.message) for x in w), flush=True)
        # skip interpreter teardown: drjit's shutdown with libLLVM 14 loaded sometimes hangs (seen
        # once in CI after the warning was printed); the warning is what this test is about
        import os
        os._exit(0)
    """
    r = _run("import drjit\n" + textwrap.dedent(code), {"DRJIT_LIBLLVM_PATH": str(LIB14)})
    assert r.returncode == 0, r.stderr
    assert "drjit was imported before lightslice_mi" in r.stdout and "libLLVM 14" in r.stdout


def test_llvm_module_does_not_import_drjit():
    r = _run("print('drjit' in sys.modules, 'mitsuba' in sys.modules)", {})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False False"


def test_setup_sh_print_libllvm_uses_selection(tmp_path):
    if shutil.which("bash") is None:
        pytest.skip("no bash")
    fake_elf(tmp_path / "libLLVM-15.so.1")
    lib = fake_elf(tmp_path / "libLLVM-18.so")
    env = dict(os.environ, DRJIT_LIBLLVM_PATH=str(lib), PYTHON=sys.executable, VENV=str(tmp_path / "novenv"))
    r = subprocess.run(
        ["bash", str(ROOT / "setup.sh"), "--print-libllvm"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == str(lib)
