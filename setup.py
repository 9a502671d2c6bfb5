"""The compiled part of piezohil: the runtime's update step (controller/_core.c). Everything else
is in pyproject.toml. ``optional=True``: an install without a C compiler still succeeds, and
controller.core then runs its numpy reference (``controller.core.BACKEND`` says so)."""
from setuptools import Extension, setup

setup(ext_modules=[Extension("controller._core", ["controller/_core.c"], optional=True,
                             extra_compile_args=["-O2"])])
