"""Only the optional compiled kernels live here; everything else is in pyproject.toml.

`optional=True`: where no C compiler is at hand the install still succeeds, and mvdepth runs its
numpy / torch code instead (slower, same numbers).
"""
from setuptools import Extension, setup

setup(ext_modules=[Extension("mvdepth_cli._native", ["mvdepth_cli/_native.c"],
                             extra_compile_args=["-O3", "-std=c11", "-fno-math-errno"], optional=True)])
