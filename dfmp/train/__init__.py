"""Learning: tokenizers, DFMP and baseline policies, networks, zarr dataset, trainer, inference API.

May import: the spine (`dfmp`) only.
"""
