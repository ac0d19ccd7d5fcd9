"""rayfarm: a batch render farm for ray-traced animation.

Parts (one subpackage each): ``scene`` (meshes, job specs, cameras), ``bvh_cache``
(SAH builders, the flat layout, the content-addressed cache), ``kernels`` (OpenCL
sources and program builds), ``scheduler`` (intake, tiling, assembly, output),
``worker`` (the tile loop) and ``queue`` (Redis key names, streams and leases).
"""

__version__ = "0.1.0"
