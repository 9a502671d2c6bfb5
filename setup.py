"""The compiled part of piezohil: the runtime's update step (controller/runtime/_core.c). Everything else
is in pyproject.toml. ``optional=True``: an install without a C compiler still succeeds, and
controller.runtime.core then runs its numpy reference (``controller.runtime.core.BACKEND`` says so)."""
from setuptools import Extension, setup

setup(ext_modules=[Extension("controller.runtime._core", ["controller/runtime/_core.c"], optional=True,
                             extra_compile_args=["-O2"])])
