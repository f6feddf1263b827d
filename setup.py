"""setuptools' build, and calbench's C libraries built for this machine on the way (kinematics.native_build), so
that the first run loads them instead of compiling them. Without a compiler the install goes on: the first run
builds them then, or keeps the torch paths. An editable install also writes the bytecode of the source tree's
modules, which pip writes for a wheel's."""

import importlib.util
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent


class BuildWithLibraries(build_py):
    """``build_py``, then :func:`kinematics.native_build.prebuild` into the package's ``_prebuilt`` folder: the
    source tree's for an editable install, the build's otherwise (the wheel carries them). An editable install then
    gets its modules' bytecode (:func:`kinematics.native_build.compile_bytecode`)."""

    def run(self) -> None:
        super().run()
        spec = importlib.util.spec_from_file_location("calbench_native_build", ROOT / "kinematics" / "native_build.py")
        assert spec is not None and spec.loader is not None
        native_build = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(native_build)  # the standard library only: no torch in the build environment
        editable = getattr(self, "editable_mode", False)
        base = ROOT if editable else Path(self.build_lib)
        notes = native_build.prebuild(ROOT, base / "kinematics" / "_prebuilt")
        if editable:
            notes += native_build.compile_bytecode(ROOT, sorted({name.split(".")[0] for name in self.packages}))
        for line in notes:
            print(line)


setup(cmdclass={"build_py": BuildWithLibraries})
