"""How the C kernel is built, shared by ``setup.py`` (at install time) and ``lurie-cert kernel --rebuild``.

Standard library only: ``setup.py`` loads this file by path, before numpy or
the package can be imported.

The interface lives in one place, ``_polish_core.h``: the ABI number
(``LC_ABI_VERSION``) and the two structs passed to the kernel (``lc_dims``,
``lc_weights``).  :func:`struct_fields` reads the struct declarations from
the header, so the ctypes mirror in :mod:`lurie_cert.fasteval` is generated,
not kept by hand; the compiled kernel reports its ABI, its struct sizes and
the hash of the sources it was compiled from, and the loader refuses a
kernel whose report differs from the header shipped beside it.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

__all__ = ["SOURCES", "EXT_NAME", "COMPILE_ARGS", "source_hash", "abi_version", "struct_fields",
           "source_defines"]

HERE = Path(__file__).resolve().parent

#: The translation unit compiled into the extension; it includes ``_kernel.c``,
#: which includes ``_polish_core.h``.
ENTRY = "_kernel_ext.c"
SOURCES = ("_kernel_ext.c", "_kernel.c", "_polish_core.h")
#: ``lurie_cert._lckernel``: a plain shared library (no Python C API), loaded with ctypes.
EXT_NAME = "_lckernel"
#: Portable flags; SIMD is chosen per CPU at load time by GCC function multiversioning
#: (``target_clones`` in ``_kernel.c``), not by ``-march=native``.
COMPILE_ARGS = ("-O3", "-ffp-contract=fast", "-std=gnu99", "-g0")


def source_hash(directory: Path = HERE) -> str:
    """16 hex digits of SHA-256 over the kernel's sources (the kernel embeds the value it was built from)."""
    h = hashlib.sha256()
    for name in SOURCES:
        h.update(name.encode() + b"\0" + (Path(directory) / name).read_bytes() + b"\0")
    return h.hexdigest()[:16]


def source_defines(directory: Path = HERE) -> list[tuple[str, str]]:
    """Macros every build passes: the source hash the kernel reports."""
    return [("LC_SOURCE_HASH", f'"{source_hash(directory)}"')]


def _header(directory: Path = HERE) -> str:
    """The header without its comments (``str.find``, not a regular expression: this runs at start-up)."""
    path = Path(directory) / "_polish_core.h"
    key = (str(path), path.stat().st_mtime_ns)
    if key not in _HEADERS:
        _HEADERS[key] = _strip_comments(path.read_text())
    return _HEADERS[key]


_HEADERS: dict = {}


def _strip_comments(text: str) -> str:
    out, i = [], 0
    while True:
        j = text.find("/*", i)
        if j < 0:
            out.append(text[i:])
            return "".join(out)
        out.append(text[i:j] + " ")
        k = text.find("*/", j + 2)
        i = len(text) if k < 0 else k + 2


def abi_version(directory: Path = HERE) -> int:
    """``LC_ABI_VERSION`` as the header defines it."""
    for line in _header(directory).splitlines():
        words = line.replace("#", " # ", 1).split()
        if words[:3] == ["#", "define", "LC_ABI_VERSION"] and len(words) == 4 and words[3].isdigit():
            return int(words[3])
    raise ValueError("_polish_core.h defines no LC_ABI_VERSION")


def struct_fields(name: str, directory: Path = HERE) -> list[tuple[str, str]]:
    """``[(field, C type), ...]`` of ``typedef struct { ... } name;`` in the header, in order.

    A pointer field's type is ``"pointer"``; declarators ``int a, b;`` and
    ``const double *x, *y;`` are split.  Anything else (arrays, bit fields,
    nested structs) raises ``ValueError``: the ctypes mirror could not follow it.
    """
    m = re.search(r"typedef\s+struct\s*\{(?P<body>[^{}]*)\}\s*" + re.escape(name) + r"\s*;", _header(directory))
    if m is None:
        raise ValueError(f"_polish_core.h has no 'typedef struct {{...}} {name};'")
    fields = []
    for decl in m.group("body").split(";"):
        decl = " ".join(decl.split())
        if not decl:
            continue
        head = re.match(r"^((?:const\s+)?(?:unsigned\s+)?[A-Za-z_][A-Za-z_0-9]*)\s*(.*)$", decl)
        if head is None:
            raise ValueError(f"{name}: cannot read the declaration {decl!r}")
        base = head.group(1).replace("const ", "")
        for item in head.group(2).split(","):
            item = item.strip()
            dm = re.fullmatch(r"(\**)\s*([A-Za-z_][A-Za-z_0-9]*)", item)
            if dm is None:
                raise ValueError(f"{name}: cannot read the declarator {item!r} in {decl!r}")
            fields.append((dm.group(2), "pointer" if dm.group(1) else base))
    return fields
