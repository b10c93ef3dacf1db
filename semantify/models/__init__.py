"""Morphable models' building blocks: skinning, samplers, safe model-file reading."""
