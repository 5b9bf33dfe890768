"""The one thing pyproject.toml cannot say: the plant's C kernel (hil_sim/plant/_ckernel.c), an optional
extension. ``pip install`` (editable or not) compiles it; without a working C compiler the install still
succeeds and the plant runs its numba kernels instead (docs/performance.md, "The plant's kernels").
``tools/build_ckernel.py`` builds it in place in a checkout without installing.

Flags: -O2, no floating-point contraction (no fused multiply-add) and no fast-math, so that the C kernel
gives the numba kernel's bits (tests/test_plant_backends.py)."""

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

FLAGS = {
    "unix": ["-O2", "-ffp-contract=off", "-fno-fast-math"],
    "mingw32": ["-O2", "-ffp-contract=off", "-fno-fast-math"],
    "msvc": ["/O2", "/fp:precise", "/fp:contract-"],
}

EXTENSIONS = [Extension("cangrip.hil_sim.plant._ckernel", ["hil_sim/plant/_ckernel.c"], optional=True)]


class BuildExt(build_ext):
    """build_ext with the compiler's own spelling of the flags above, linked against libm where there is one:
    an unversioned reference to a libm function binds to glibc's oldest version of it (``hypot``: the
    errno-setting compat wrapper), a linked one to the current version, the one numba calls."""

    def build_extensions(self) -> None:
        kind = self.compiler.compiler_type
        for ext in self.extensions:
            ext.extra_compile_args = FLAGS.get(kind, [])
            ext.libraries = ["m"] if kind in ("unix", "mingw32") else []
        super().build_extensions()


if __name__ == "__main__":  # as pip's build backend runs it too
    setup(ext_modules=EXTENSIONS, cmdclass={"build_ext": BuildExt})
