"""The package build's C++ part: tempjax's CPU kernels (tempjax/_native/kernels.cc) as optional
extension modules, compiled against the XLA FFI headers of the jaxlib the build sees.

On x86-64 the kernels are built three times, for x86-64-v4 (AVX-512, with 512-bit vectors),
x86-64-v3 (AVX2, FMA) and the x86-64 baseline; tempjax picks the best one this CPU runs when it
loads (tempjax/_native/__init__.py), so one wheel serves every x86-64 machine. Elsewhere there is
one plain build. The variants compile in parallel.

The extensions are optional: where they cannot be built (no C++ compiler, no jaxlib headers, a
compiler setuptools does not drive the Unix way) the install still succeeds, and tempjax runs its
pure-JAX kernels, saying so once with a RuntimeWarning. Everything else about the package is in
pyproject.toml.
"""
from __future__ import annotations

import importlib.util
import os
import platform
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

SOURCE = "tempjax/_native/kernels.cc"
# The headers it includes: a change to one of them rebuilds the extension.
HEADERS = ("tempjax/_native/persistence.h",)
PACKAGE = "tempjax._native"

# (module, variant, flags), the longest to compile first (the variants compile in parallel).
# The baseline names its target explicitly: some compilers default to a newer one, and the
# baseline module is the one imported on every CPU.
X86_64_VARIANTS = (
    ("_kernels_v4", "x86-64-v4", ["-march=x86-64-v4", "-mtune=generic",
                                  "-mprefer-vector-width=512"]),
    ("_kernels_v3", "x86-64-v3", ["-march=x86-64-v3", "-mtune=generic"]),
    ("_kernels", "x86-64", ["-march=x86-64", "-mtune=generic"]),
)
# No floating-point traps (lets the compiler vectorise conditional float code); no debug
# information.
FLAGS = ["-std=c++17", "-O3", "-fno-trapping-math", "-fvisibility=hidden", "-g0"]


def ffi_include_dir() -> Path | None:
    """What jax.ffi.include_dir() gives, found without importing jax or jaxlib."""
    spec = importlib.util.find_spec("jaxlib")
    for location in (spec.submodule_search_locations or []) if spec else []:
        include = Path(location) / "include"
        if (include / "xla" / "ffi" / "api" / "ffi.h").is_file():
            return include
    return None


def is_x86_64() -> bool:
    return platform.machine().lower() in ("x86_64", "amd64")


def extensions() -> list[Extension]:
    include = ffi_include_dir()
    if include is None:
        print("tempjax: jaxlib's XLA FFI headers were not found; the C++ kernels are not built "
              "(tempjax will run its pure-JAX kernels)")
        return []
    # The kernels run on XLA's intra-op thread pool, in the FFI since jaxlib 0.5.
    if "class ThreadPool" not in (include / "xla" / "ffi" / "api" / "ffi.h").read_text():
        print(f"tempjax: the XLA FFI headers in {include} have no thread pool (jaxlib < 0.5); "
              "the C++ kernels are not built (tempjax will run its pure-JAX kernels)")
        return []
    variants = X86_64_VARIANTS if is_x86_64() else (("_kernels", "plain", []),)
    return [Extension(f"{PACKAGE}.{module}", [SOURCE], depends=list(HEADERS),
                      include_dirs=[str(include)],
                      define_macros=[("TEMPJAX_MODULE", module), ("TEMPJAX_VARIANT", variant)],
                      extra_compile_args=FLAGS + flags, language="c++", optional=True)
            for module, variant, flags in variants]


class BuildKernels(build_ext):
    """build_ext with the variants compiled in parallel, and nothing built by compilers that do
    not take GCC's flags (MSVC)."""

    def finalize_options(self):
        super().finalize_options()
        if self.parallel is None:
            self.parallel = max(min(os.cpu_count() or 1, len(self.extensions or [])), 1)

    def build_extensions(self):
        if self.compiler.compiler_type != "unix":
            print(f"tempjax: the C++ kernels are not built with the {self.compiler.compiler_type} "
                  "compiler (tempjax will run its pure-JAX kernels)")
            return
        super().build_extensions()

    def build_extension(self, ext):
        # The variants share one source, and build_ext names an object file after its source:
        # each variant compiles a file of its own that includes the source.
        variant = Path(self.build_temp) / "variants" / (ext.name.rpartition(".")[2] + ".cc")
        variant.parent.mkdir(parents=True, exist_ok=True)
        text = f'#include "{Path(SOURCE).resolve().as_posix()}"\n'
        if not variant.is_file() or variant.read_text() != text:
            variant.write_text(text)
        ext.sources, ext.depends = [str(variant)], [SOURCE, *HEADERS]
        super().build_extension(ext)


setup(ext_modules=extensions(), cmdclass={"build_ext": BuildKernels})
