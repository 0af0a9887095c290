"""The compiled kernel of tagvio (everything else is declared in pyproject.toml).

pip builds it (Cython, then the C compiler) on install; tagvio/tagpose_kernel.pyx's
docstring says why it is compiled.
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("tagvio.tagpose_kernel", ["tagvio/tagpose_kernel.pyx"])])
