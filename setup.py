"""Build of the compiled kernel; everything else about the package is in pyproject.toml.

Why a setuptools ``Extension`` (not cffi, meson-python or scikit-build-core):
the kernel is one C file with no Python C API, called through ctypes with
raw array pointers; the package already builds with setuptools, whose
editable install (``pip install -e .``, what CI uses) compiles extensions
in place; no new build or run-time dependency is needed; and the opt-in
native rebuild (``lurie-cert kernel --rebuild``) needs only a C compiler,
not Python's headers.  The header stays the one source of the interface:
the ctypes mirror is generated from it (``lurie_cert/_kernel_build.py``) and
checked against the binary when it is loaded.

The extension is optional: without a working C compiler the install still
succeeds, and ``evaluate`` falls back to numpy and says why.  It is built
for the stable ABI (``abi3``: it uses no Python API at all), so one wheel
per platform serves every CPython from 3.11.
"""

import importlib.util
import os
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

HERE = Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("_kernel_build", HERE / "lurie_cert" / "_kernel_build.py")
kb = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(kb)


class BuildKernel(build_ext):
    """Compile the kernel; retry without function multiversioning if the compiler refuses it."""

    def build_extension(self, ext):
        try:
            super().build_extension(ext)
        except Exception as exc:  # CompileError from distutils or setuptools' vendored copy
            if ("LC_NO_CLONES", "1") in ext.define_macros:
                raise
            print(f"lurie-cert: compiling the kernel with SIMD variants failed ({exc}); retrying with plain code")
            ext.define_macros.append(("LC_NO_CLONES", "1"))
            self.force = True
            super().build_extension(ext)


# LURIE_CERT_NO_SIMD_VARIANTS=1: one portable variant only (a third of the compile time; the
# wheel test uses it, and a packager who wants one code path can too).
_plain = [("LC_NO_CLONES", "1")] if os.environ.get("LURIE_CERT_NO_SIMD_VARIANTS") else []
kernel = Extension(
    f"lurie_cert.{kb.EXT_NAME}",
    sources=[f"lurie_cert/{kb.ENTRY}"],
    depends=[f"lurie_cert/{name}" for name in kb.SOURCES],
    define_macros=kb.source_defines(HERE / "lurie_cert") + _plain,
    extra_compile_args=list(kb.COMPILE_ARGS),
    libraries=["m"],
    optional=True,
    py_limited_api=True,
)

setup(ext_modules=[kernel], cmdclass={"build_ext": BuildKernel},
      options={"bdist_wheel": {"py_limited_api": "cp311"}})
