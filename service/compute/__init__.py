"""Computation: the OpenCL device and its one pair-sum primitive, the engine (distances and
gradients) and distance matrices. Knows nothing of storage or HTTP."""
