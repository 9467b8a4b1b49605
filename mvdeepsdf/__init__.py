"""mvdeepsdf: the DeepSDF decoder, latent fitting, the MV-DeepSDF set network, meshing, metrics.

Needs torch (``pip install '.[train]'``). It meets pcgen only in the shard schemas of
``data_manifests``; it never imports pcgen.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
