"""pcgen: a PCGen-style virtual LiDAR over normalised vehicle meshes (no torch).

Submodules: ``lidar`` (sensor models), ``meshes`` (sources, normalisation, procedural vehicles),
``poses``, ``beams`` and ``scan`` (one sweep), ``raycast`` (Embree back ends), ``render`` (one
vehicle), ``job`` (the batch job writing shards), ``preview`` and ``cli``.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
