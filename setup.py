"""The optional C kernel (``flockctl sim --kernel c``, the field law's tick); the rest: pyproject.toml.

``optional=True``: where the extension does not build (no C compiler, no Python headers) the
install still succeeds and ``flockctl._ckernel`` is just absent (numpy, the default and the
reference, runs everything). No -ffast-math: the kernel must match the numpy form to rounding,
and -ffp-contract=off keeps the compiler from fusing multiply-adds (it would on aarch64).
"""

import sys

from setuptools import Extension, setup

flags = [] if sys.platform == "win32" else ["-O2", "-ffp-contract=off"]

setup(ext_modules=[Extension("flockctl._ckernel", ["flockctl/_ckernel.c"], optional=True,
                             extra_compile_args=flags)])
