"""Builds jaxhand's native float32 FK (and closed-form IK) kernel at install time (everything else is in
pyproject.toml). The kernel is optional: without a compiler, or when the build fails,
the install succeeds, the build record says why, and jaxhand runs its XLA path."""

import importlib.util
import os
import sys
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

HERE = Path(__file__).resolve().parent


def _native_build():
    # by path: importing the jaxhand package here would import jax, which the build lacks
    spec = importlib.util.spec_from_file_location("_jaxhand_native_build", HERE / "jaxhand" / "_native" / "build.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class BuildNativeKernel(build_ext):
    """Compiles the kernel with ``jaxhand/_native/build.py`` (not distutils' compiler, which
    would build C++ with the C compiler) and writes its build record beside it."""

    def build_extension(self, ext):
        native = _native_build()
        out = Path(self.get_ext_fullpath(ext.name))
        try:
            import jaxlib
        except ImportError:
            record = {"built": False, "reason": "jaxlib was not importable at build time (no FFI headers)"}
        else:
            try:
                record = native.build(out, Path(jaxlib.__file__).parent / "include")
            except Exception as e:  # noqa: BLE001 - any failure: install without the kernel, say why
                record = {"built": False, "reason": str(e).splitlines()[0] if str(e) else type(e).__name__}
            record["jaxlib"] = jaxlib.__version__
        if not record["built"]:
            out.unlink(missing_ok=True)
            sys.stderr.write(f"jaxhand: native FK kernel not built ({record['reason']}); "
                             "float32 FK will use the XLA path\n")
        native.write_record(native.record_path(out), record)

    def copy_extensions_to_source(self):
        # editable installs: the library (if built) and its record, and no stale library
        build_py = self.get_finalized_command("build_py")
        native = _native_build()
        for ext in self.extensions:
            inplace_file, regular_file = self._get_inplace_equivalent(build_py, ext)
            if not os.path.exists(regular_file):
                Path(inplace_file).unlink(missing_ok=True)
            self.copy_file(native.record_path(regular_file), native.record_path(inplace_file), level=self.verbose)
        super().copy_extensions_to_source()


setup(
    ext_modules=[Extension("jaxhand._native._fingertip_poses", sources=["jaxhand/_native/fingertip_poses.cc"],
                           optional=True)],
    cmdclass={"build_ext": BuildNativeKernel},
)
