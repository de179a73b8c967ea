"""Checkpoints: the complete state of a run in one HDF5 file, written collectively.

A checkpoint is ``DIR/ckpt_{step:08d}.h5``. Cells are stored keyed by cell id, never by
rank: every per-cell array is concatenated over the cells in increasing id order, so the
file's datasets do not depend on how many ranks wrote it or which rank owned which cell,
and any number of ranks can read it back with any distribution. The schema, the atomic
write protocol and the validity checks are documented in docs/checkpoints.md.

A cell is a "pack" dict (``CellStore.pack`` plus ``parent`` and ``birth_time``)::

    {"id": int, "X": (n,3) f8, "x": (n,3) f8, "x_last": (n,3) f8 | None,
     "tets": (m,4) i8, "tris": (k,3) i8, "sets": {name: (s,) i8},
     "age": float, "g": float, "phase": int, "lam": float, "mu": float,
     "parent": int (-1: none), "birth_time": float}

with node indices local to the cell. Run metadata is a flat dict whose values are None,
bool, int, float, str (HDF5 attributes), numpy arrays of bool/int/uint/float dtype
(datasets) or JSON-serialisable lists/tuples/dicts (JSON text; tuples come back as lists,
numpy values inside them as Python numbers). See ``write``.

All functions taking ``comm`` are collective over it (ranks that own no cell take part);
``comm=None`` means this process alone.

The package's modules: ``schema`` (version, errors, packs, metadata encoding, CRCs),
``h5io`` (contiguous-block HDF5 I/O), ``writer`` (the atomic collective write, the
free-space check, rotation), ``reader`` (checks, reading any rank's share, validation,
``latest``) and ``tools`` (export, info). Import from the package.
"""
from hpccell.checkpoint.reader import latest, read_cells, read_meta, validate
from hpccell.checkpoint.schema import (FORMAT, SCHEMA_VERSION, CheckpointError, CheckpointWriteError, cell_crc,
                                       checkpoint_path, normalise_pack, parallel_io)
from hpccell.checkpoint.tools import export_npz, info, scene_name
from hpccell.checkpoint.writer import write

__all__ = ["FORMAT", "SCHEMA_VERSION", "CheckpointError", "CheckpointWriteError", "cell_crc", "checkpoint_path",
           "export_npz", "info", "latest", "normalise_pack", "parallel_io", "read_cells", "read_meta", "scene_name",
           "validate", "write"]
