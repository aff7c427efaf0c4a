"""The compiled evaluation kernel: finding, checking and loading it, and the opt-in native rebuild.

The kernel (``_kernel.c``, which includes ``_polish_core.h``) is compiled
when the package is built (``setup.py``) into ``lurie_cert/_lckernel*``, a
plain shared library shipped in the platform wheel and loaded with ctypes.
Nothing is compiled at run time unless asked: :func:`rebuild_kernel` (the
command ``lurie-cert kernel --rebuild``) compiles it with the system C
compiler into a directory the user owns (``$LURIE_CERT_CACHE``, else
``$XDG_CACHE_HOME/lurie-cert``, else ``~/.cache/lurie-cert``), mode 0700;
a kernel there is loaded only if it and its directory belong to the user
and nobody else can write them, and only if it was compiled from the
sources installed beside this module.  Nothing is ever loaded from a shared
temporary directory.

Before a kernel is called, its report is compared with the header: the ABI
number (``LC_ABI_VERSION``), the hash of the sources it was compiled from,
and the sizes of ``lc_dims`` and ``lc_weights``, whose ctypes mirrors are
generated from the header's declarations (``lurie_cert._kernel_build``).
A kernel that cannot be loaded raises :class:`~lurie_cert.errors.KernelUnavailable`
with the reason; the outcome is decided once per process.
"""

from __future__ import annotations

import ctypes
import os
import stat
import sys
import threading
from importlib.machinery import EXTENSION_SUFFIXES
from pathlib import Path

from . import _kernel_build as kb
from .errors import KernelUnavailable

__all__ = ["kernel_status", "load_kernel", "rebuild_kernel", "user_kernel_dir", "struct_type", "KernelUnavailable"]

HERE = Path(__file__).resolve().parent
_LOCK = threading.Lock()
_STATE: dict = {"tried": False, "lib": None, "path": None, "error": None, "notes": []}
_CTYPES = {"int64_t": ctypes.c_int64, "int32_t": ctypes.c_int32, "int": ctypes.c_int, "double": ctypes.c_double,
           "float": ctypes.c_float, "uint64_t": ctypes.c_uint64, "uint8_t": ctypes.c_uint8, "int8_t": ctypes.c_int8,
           "pointer": ctypes.c_void_p}
_STRUCTS: dict = {}
_ENTRY_POINTS = ("lc_eval_f64", "lc_eval_f32", "lc_eval_scalar")
_REBUILD_TIMEOUT = 600  # seconds, once per explicit rebuild (the SIMD variants take a minute)


def struct_type(name: str) -> type:
    """The ctypes mirror of the header's ``name`` struct (``"lc_dims"`` or ``"lc_weights"``)."""
    if name not in _STRUCTS:
        fields = kb.struct_fields(name, HERE)
        unknown = sorted({t for _, t in fields if t not in _CTYPES})
        if unknown:
            raise KernelUnavailable(f"{name} in _polish_core.h has field types the loader does not know: {unknown}")
        _STRUCTS[name] = type(name, (ctypes.Structure,), {"_fields_": [(f, _CTYPES[t]) for f, t in fields]})
    return _STRUCTS[name]


def user_kernel_dir() -> Path:
    """Where :func:`rebuild_kernel` writes: ``$LURIE_CERT_CACHE``, ``$XDG_CACHE_HOME/lurie-cert`` or
    ``~/.cache/lurie-cert``."""
    env = os.environ.get("LURIE_CERT_CACHE")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "lurie-cert"


def _lib_suffix() -> str:
    return ".dll" if os.name == "nt" else ".so"


def _user_kernel_path(source_hash: str) -> Path:
    return user_kernel_dir() / f"lurie_kernel_{source_hash}{_lib_suffix()}"


def _untrusted(path: Path) -> str | None:
    """Why ``path`` must not be loaded or written into (None: it belongs to the user, and only the user can write it).

    Without ``os.getuid`` (Windows) ownership cannot be read; there the
    directory is trusted as the user's profile is.
    """
    try:
        st = path.stat()
    except OSError as exc:
        return f"{path}: {exc.strerror or exc}"
    getuid = getattr(os, "getuid", None)
    if getuid is None:
        return None
    if st.st_uid != getuid():
        return f"{path} belongs to uid {st.st_uid}, not to this user (uid {getuid()})"
    if stat.S_IMODE(st.st_mode) & 0o022:
        return f"{path} is writable by other users (mode {stat.S_IMODE(st.st_mode):o})"
    return None


def _shipped_kernel() -> Path | None:
    for suffix in EXTENSION_SUFFIXES:
        p = HERE / f"{kb.EXT_NAME}{suffix}"
        if p.is_file():
            return p
    return None


def _check(lib: ctypes.CDLL, path: Path, source_hash: str) -> None:
    """Refuse a kernel whose ABI, source hash or struct sizes differ from the header's."""
    try:
        lib.lc_source_hash.restype = ctypes.c_char_p
        for name in ("lc_sizeof_dims", "lc_sizeof_weights"):
            getattr(lib, name).restype = ctypes.c_int64
        abi, built_from = lib.lc_abi_version(), lib.lc_source_hash().decode()
        sizes = (lib.lc_sizeof_dims(), lib.lc_sizeof_weights())
        for name in _ENTRY_POINTS:
            getattr(lib, name).restype = ctypes.c_int64
    except AttributeError as exc:
        raise KernelUnavailable(f"{path} is not a lurie-cert kernel of this version ({exc})") from None
    want_abi = kb.abi_version(HERE)
    if abi != want_abi:
        raise KernelUnavailable(f"{path} has kernel ABI {abi}, the installed header {want_abi}: "
                                "reinstall the package (pip install .) or run 'lurie-cert kernel --rebuild'")
    if built_from != source_hash:
        raise KernelUnavailable(f"{path} was compiled from other sources than the _kernel.c and _polish_core.h "
                                "installed beside it (a stale build): reinstall the package (pip install -e . "
                                "in a checkout) or run 'lurie-cert kernel --rebuild'")
    mirror = (ctypes.sizeof(struct_type("lc_dims")), ctypes.sizeof(struct_type("lc_weights")))
    if sizes != mirror:
        raise KernelUnavailable(f"{path}: struct sizes {sizes} in C, {mirror} in the ctypes mirror of the header")


def _open() -> tuple[ctypes.CDLL, Path, list[str]]:
    if os.environ.get("LURIE_CERT_NO_KERNEL"):
        raise KernelUnavailable("disabled by LURIE_CERT_NO_KERNEL")
    try:
        source_hash = kb.source_hash(HERE)
    except OSError as exc:
        raise KernelUnavailable(f"the kernel's sources are missing from the installation ({exc})") from None
    notes = []
    candidates = []
    user = _user_kernel_path(source_hash)
    if user.is_file():
        why = _untrusted(user.parent) or _untrusted(user)
        if why:
            notes.append(f"ignored the rebuilt kernel {user}: {why}")
        else:
            candidates.append(user)
    shipped = _shipped_kernel()
    if shipped is not None:
        candidates.append(shipped)
    if not candidates:
        raise KernelUnavailable("this installation has no compiled kernel (no working C compiler when the package "
                                "was built): reinstall with one, or run 'lurie-cert kernel --rebuild'"
                                + (f"; {notes[0]}" if notes else ""))
    errors = []
    for path in candidates:
        try:
            lib = ctypes.CDLL(str(path))
        except OSError as exc:
            errors.append(f"loading {path} failed: {exc}")
            continue
        try:
            _check(lib, path, source_hash)
        except KernelUnavailable as exc:
            errors.append(exc.reason)
            continue
        return lib, path, notes + errors
    raise KernelUnavailable("; ".join(notes + errors))


def load_kernel() -> ctypes.CDLL:
    """The checked kernel library; raises :class:`KernelUnavailable` with the reason (decided once per process)."""
    with _LOCK:
        if not _STATE["tried"]:
            _STATE["tried"] = True
            try:
                lib, path, notes = _open()
                _STATE.update(lib=lib, path=str(path), error=None, notes=notes)
            except KernelUnavailable as exc:
                _STATE.update(lib=None, path=None, error=exc.reason)
        if _STATE["lib"] is None:
            raise KernelUnavailable(_STATE["error"])
        return _STATE["lib"]


def kernel_status() -> dict:
    """``{"available", "path", "reason", "simd", "abi", "notes"}``: which kernel loads here, or why none does."""
    try:
        lib = load_kernel()
    except KernelUnavailable:
        lib = None
    simd = None
    if lib is not None:
        lib.lc_simd_target.restype = ctypes.c_char_p
        simd = lib.lc_simd_target().decode()
    return {"available": lib is not None, "path": _STATE["path"], "reason": _STATE["error"], "simd": simd,
            "abi": kb.abi_version(HERE), "notes": list(_STATE["notes"])}


def _reset() -> None:
    with _LOCK:
        _STATE.update(tried=False, lib=None, path=None, error=None, notes=[])


def _split_words(text: str) -> list[str]:
    """Words of a compiler command as a shell splits them (``CC="ccache gcc"``)."""
    import shlex

    return shlex.split(text, posix=os.name != "nt")


def _compiler() -> list[str]:
    import shutil

    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if not cc:
        raise KernelUnavailable("no C compiler found (set CC, e.g. CC=gcc or CC='ccache gcc')")
    words = _split_words(cc)
    if not words:
        raise KernelUnavailable(f"CC={cc!r} names no compiler")
    return words


def _prepare_dir(d: Path) -> None:
    """Create ``d`` mode 0700, or check that the existing one is the user's and only the user can write it.

    An existing directory is never re-moded (``LURIE_CERT_CACHE`` may name
    one the user shares read access to); a shared one such as ``/tmp`` is refused.
    """
    if d.is_symlink():
        raise KernelUnavailable(f"{d} is a symbolic link: refusing to compile into it")
    try:
        d.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        raise KernelUnavailable(f"cannot create {d}: {exc.strerror or exc}") from None
    why = _untrusted(d)
    if why:
        raise KernelUnavailable(f"refusing to compile into {why}")


def rebuild_kernel(*, native: bool = False, force: bool = False) -> dict:
    """Compile the kernel with the system C compiler into :func:`user_kernel_dir` (explicit opt-in).

    Parameters
    ----------
    native : bool
        Compile for this machine's CPU (``-march=native``) instead of the
        portable build with SIMD variants chosen at load time.  ``$CC``
        names the compiler (split as a shell would: ``ccache gcc``) and
        ``$CFLAGS`` is added after the package's own flags.
    force : bool
        Retry a compilation that failed before with the same compiler and
        flags (failures are remembered in the directory, with the message).

    Returns
    -------
    dict
        :func:`kernel_status` after the rebuild, plus ``"built"`` (the path).

    Raises
    ------
    KernelUnavailable
        No compiler, an untrusted directory, or a failed compilation (with the compiler's message).
    """
    import hashlib
    import subprocess
    import tempfile

    cc = _compiler()
    d = user_kernel_dir()
    _prepare_dir(d)
    source_hash = kb.source_hash(HERE)
    out = _user_kernel_path(source_hash)
    # $CFLAGS last, so that it can override ours (as setuptools reads it for the install-time build)
    flags = [*kb.COMPILE_ARGS, *(["-march=native", "-DLC_NO_CLONES"] if native else []),
             *_split_words(os.environ.get("CFLAGS", ""))]
    key = hashlib.sha256(repr((source_hash, cc, flags, sys.platform)).encode()).hexdigest()[:16]
    failed = d / f"lurie_kernel_{key}.failed"
    if failed.is_file() and not force:
        raise KernelUnavailable(f"compiling the kernel failed before with this compiler and these flags "
                                f"({failed.read_text().strip()}); fix the compiler and rerun with --force")
    defines = [f"-D{name}={value}" for name, value in kb.source_defines(HERE)]
    attempts = [[]] if native else [[], ["-DLC_NO_CLONES"]]
    errors = []
    for extra in attempts:
        fd, tmp = tempfile.mkstemp(dir=d, prefix=".build-", suffix=_lib_suffix())
        os.close(fd)
        cmd = [*cc, *flags, *extra, *defines, "-shared", "-fPIC", str(HERE / kb.ENTRY), "-o", tmp, "-lm"]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=_REBUILD_TIMEOUT)
        except (OSError, subprocess.SubprocessError) as exc:
            errors.append(f"{' '.join(cc)}: {exc}")
            proc = None
        try:
            if proc is not None and proc.returncode == 0:
                os.replace(tmp, out)
                failed.unlink(missing_ok=True)
                break
            if proc is not None:
                lines = proc.stderr.strip().splitlines()
                errors.append(lines[-1] if lines else f"exit code {proc.returncode}")
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    else:
        failed.write_text("; ".join(errors) + "\n")
        raise KernelUnavailable(f"compiling the kernel failed: {'; '.join(errors)}")
    _reset()
    status = kernel_status()
    status["built"] = str(out)
    if status["path"] != str(out):
        raise KernelUnavailable(f"the rebuilt kernel {out} does not load: {status['reason'] or status['notes']}")
    return status
