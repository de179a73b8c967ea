"""Partitioning of the cell graph and migration plans (no PETSc, no physics)."""
from decomposition.diffusion import diffuse  # noqa: F401
from decomposition.graph import CellGraph, HaloStats, cell_graph, edge_cut, halo_stats, part_weights  # noqa: F401
from decomposition.metis import partition  # noqa: F401
from decomposition.migration import MigrationPlan, match_parts, migration_plan, repartition  # noqa: F401
from decomposition.partition import contiguous_partition, imbalance  # noqa: F401
