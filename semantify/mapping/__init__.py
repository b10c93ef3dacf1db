"""The mapping stage: the mapper, its training, the bundle, zero-shot fitting."""
