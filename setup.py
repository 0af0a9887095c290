"""The compiled kernels of tagvio (everything else is declared in pyproject.toml).

pip builds them (Cython, then the C compiler) on install; each .pyx's docstring says why
it is compiled.
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension("tagvio.tagpose_kernel", ["tagvio/tagpose_kernel.pyx"]),
        Extension("tagvio.pnp_kernel", ["tagvio/pnp_kernel.pyx"]),
        Extension("tagvio.obs_kernel", ["tagvio/obs_kernel.pyx"]),
        Extension("tagvio.camera_kernel", ["tagvio/camera_kernel.pyx"]),
        Extension("tagvio.apriltag_kernel", ["tagvio/apriltag_kernel.pyx"]),
        Extension("tagvio.schema_fast", ["tagvio/schema_fast.pyx"]),  # generated: tagvio/schema.py
    ]
)
