"""Low-level HDF5 I/O: one contiguous block of rows per dataset and rank (collective
MPI-IO where h5py has it), the cells' split over the writers, the file's opening."""
from __future__ import annotations


import numpy as np
from h5py import h5d, h5fd, h5p, h5s



# -- low-level I/O: one contiguous block (start, count) of rows per dataset and rank ------
def _space(dset, start: int, count: int):
    fs = dset.id.get_space()
    fs.select_none()
    if count > 0:
        rest = tuple(dset.shape[1:])
        fs.select_hyperslab((start,) + (0,) * len(rest), (count,) + rest)
    return fs


def _put(dset, start: int, buf, dxpl) -> None:
    """Write ``buf`` into rows ``start:start+len(buf)`` of dset. Collective when dxpl is:
    then every rank calls it for every dataset, with its own (maybe no) rows."""
    if dset.size == 0:
        return  # the same on every rank: HDF5 cannot select in an empty dataset
    buf = np.ascontiguousarray(buf, dset.dtype)
    if dxpl is None and buf.size == 0:
        return
    dset.id.write(h5s.create_simple(buf.shape), _space(dset, start, len(buf)), buf, dxpl=dxpl)


def _get(dset, start: int, count: int, dxpl) -> np.ndarray:
    """Rows ``start:start+count`` of dset (collective when dxpl is)."""
    buf = np.empty((count,) + tuple(dset.shape[1:]), dset.dtype)
    if dset.size == 0 or (dxpl is None and count == 0):
        return buf
    dset.id.read(h5s.create_simple(buf.shape), _space(dset, start, count), buf, dxpl=dxpl)
    return buf


def _collective_dxpl():
    dxpl = h5p.create(h5p.DATASET_XFER)
    dxpl.set_dxpl_mpio(h5fd.MPIO_COLLECTIVE)
    return dxpl


def _create(group, name, shape, dtype):
    """A contiguous dataset whose space is never pre-filled (every element is written)."""
    dcpl = h5p.create(h5p.DATASET_CREATE)
    dcpl.set_fill_time(h5d.FILL_TIME_NEVER)
    return group.create_dataset(name, shape=shape, dtype=dtype, dcpl=dcpl)


def _split(n_nodes: np.ndarray, parts: int) -> np.ndarray:
    """Bounds 0 = b_0 <= ... <= b_parts = n: part r takes the cells b_r:b_{r+1} of the id
    order, balanced by nodes + 1 per cell."""
    cum = np.concatenate([[0], np.cumsum(np.asarray(n_nodes, np.int64) + 1)])
    b = np.searchsorted(cum, cum[-1] * np.arange(parts + 1) / max(parts, 1), side="left")
    b = np.minimum(b, len(cum) - 1)
    b[0], b[-1] = 0, len(cum) - 1
    return b.astype(np.int64)


def _exchange(comm, send: list) -> list:
    """alltoall of Python objects (send[r] goes to rank r); identity on one process."""
    return send if comm is None or comm.size == 1 else comm.alltoall(send)
