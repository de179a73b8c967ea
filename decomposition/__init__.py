"""Partitioning of the cell graph and migration plans (no PETSc, no physics)."""
from decomposition.partition import contiguous_partition, imbalance  # noqa: F401
