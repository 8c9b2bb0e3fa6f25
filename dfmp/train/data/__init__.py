"""Training data: the zarr replay-buffer reader, the sequence sampler, the min/max normalizer, the
training dataset with its episode split, and a synthetic-dataset writer for tests and demos."""
