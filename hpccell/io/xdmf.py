"""ParaView output: cell surfaces as XDMF + HDF5, one file set per output step.

Each output step writes ``NAME_NNNNN.h5`` (surface node coordinates, triangles, per-node
and per-cell fields) and ``NAME_NNNNN.xmf`` describing it; ``NAME.xmf`` is a temporal
collection of all steps so far, rewritten atomically (temporary name + rename) at every
step, so ParaView can open it while a run is going and after a crash. Rank 0 writes;
the surfaces of the cells on other ranks are gathered first (Collective).
"""
from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np

from hpccell.parallel import agreed_write


class SurfaceSeries:
    def __init__(self, comm, out_dir: str | Path, name: str = "cells"):
        self.comm = comm
        self.dir = Path(out_dir)
        self.name = name
        self.steps: list[tuple[float, str]] = []

    def write(self, time: float, x: np.ndarray, tris: np.ndarray, node_fields: dict[str, np.ndarray],
              cell_of_tri: np.ndarray, cell_fields: dict[str, np.ndarray]) -> None:
        """Collective. ``x`` (n, 3) node positions of this rank's cells, ``tris`` (k, 3)
        local surface triangles, node fields (n,) or (n, 3), ``cell_of_tri`` (k,) local
        cell index of each triangle, cell fields (n_cells,)."""
        parts = self.comm.gather((x, tris, node_fields, cell_of_tri, cell_fields), root=0)
        stem = f"{self.name}_{len(self.steps):05d}"
        written = [self.dir / f"{stem}.h5", self.dir / f"{stem}.xmf.tmp", self.dir / f"{self.name}.xmf.tmp"]

        def cleanup():  # a step that failed half-way leaves nothing (the collection stays as it was)
            for p in written:
                p.unlink(missing_ok=True)
        # rank 0 writes; its OSError (a full disk) is raised on every rank alike
        agreed_write(self.comm, lambda: self._write_step(stem, time, parts), self.dir / f"{stem}.h5", "surfaces",
                     cleanup)

    def _write_step(self, stem: str, time: float, parts: list) -> None:
        """Rank 0: the gathered parts as one step's HDF5 and XDMF files, and the collection."""
        X, T = [], []
        nf = {k: [] for k in parts[0][2]}
        cf = {k: [] for k in parts[0][4]}
        n_off = 0
        for xp, tp, nfp, ctp, cfp in parts:
            used = np.unique(tp)
            remap = -np.ones(len(xp), dtype=np.int64)
            remap[used] = np.arange(len(used)) + n_off
            X.append(xp[used])
            T.append(remap[tp])
            for k in nf:
                nf[k].append(np.asarray(nfp[k])[used])
            for k in cf:
                cf[k].append(np.asarray(cfp[k])[ctp])  # per triangle: ParaView cell data
            n_off += len(used)
        X = np.concatenate(X) if X else np.empty((0, 3))
        T = np.concatenate(T) if T else np.empty((0, 3), np.int64)
        with h5py.File(self.dir / f"{stem}.h5", "w") as h5:
            h5["geometry"] = X
            h5["topology"] = T.astype(np.int64)
            for key, vals in nf.items():
                h5[f"node/{key}"] = np.concatenate(vals)
            for key, vals in cf.items():
                h5[f"cell/{key}"] = np.concatenate(vals)
        grid = _grid_xml(stem, time, len(X), len(T),
                         {k: np.concatenate(v) for k, v in nf.items()}, {k: np.concatenate(v) for k, v in cf.items()})
        _atomic_write(self.dir / f"{stem}.xmf", _document(grid))
        collection = "\n".join(g for _, g in self.steps + [(time, grid)])
        _atomic_write(self.dir / f"{self.name}.xmf",
                      _document(f'<Grid Name="{self.name}" GridType="Collection" CollectionType="Temporal">\n'
                                f"{collection}\n</Grid>"))
        self.steps.append((time, grid))


def _attr(name: str, center: str, stem: str, group: str, arr: np.ndarray) -> str:
    kind = "Vector" if arr.ndim == 2 and arr.shape[1] == 3 else "Scalar"
    dims = " ".join(str(d) for d in arr.shape)
    nt = "Int" if np.issubdtype(arr.dtype, np.integer) else "Float"
    prec = 8 if arr.dtype.itemsize == 8 else 4
    return (f'<Attribute Name="{name}" AttributeType="{kind}" Center="{center}">'
            f'<DataItem Dimensions="{dims}" NumberType="{nt}" Precision="{prec}" Format="HDF">'
            f"{stem}.h5:/{group}/{name}</DataItem></Attribute>")


def _grid_xml(stem, time, n_nodes, n_tris, node_fields, cell_fields) -> str:
    attrs = [_attr(k, "Node", stem, "node", v) for k, v in node_fields.items()]
    attrs += [_attr(k, "Cell", stem, "cell", v) for k, v in cell_fields.items()]
    return (f'<Grid Name="{stem}" GridType="Uniform"><Time Value="{time:.10g}"/>'
            f'<Topology TopologyType="Triangle" NumberOfElements="{n_tris}">'
            f'<DataItem Dimensions="{n_tris} 3" NumberType="Int" Precision="8" Format="HDF">{stem}.h5:/topology'
            f"</DataItem></Topology>"
            f'<Geometry GeometryType="XYZ"><DataItem Dimensions="{n_nodes} 3" NumberType="Float" Precision="8" '
            f'Format="HDF">{stem}.h5:/geometry</DataItem></Geometry>' + "".join(attrs) + "</Grid>")


def _document(body: str) -> str:
    return ('<?xml version="1.0" ?>\n<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>\n<Xdmf Version="3.0">\n<Domain>\n'
            f"{body}\n</Domain>\n</Xdmf>\n")


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def read_step(h5_path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of one output step (for tests and analysis)."""
    out = {}
    with h5py.File(h5_path, "r") as h5:
        h5.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
    return out
