"""Training data: the zarr replay-buffer reader, the sequence sampler, the min/max normalizer, the
training dataset with its episode split, and a toy bimodal dataset (``synthetic``) to try training without collecting."""
