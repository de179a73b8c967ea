"""Checkpoints: the complete state of a run in one HDF5 file, written collectively.

A checkpoint is ``DIR/ckpt_{step:08d}.h5``. Cells are stored keyed by cell id, never by
rank: every per-cell array is concatenated over the cells in increasing id order, so the
file's datasets do not depend on how many ranks wrote it or which rank owned which cell,
and any number of ranks can read it back with any distribution. The schema, the atomic
write protocol and the validity checks are documented in docs/checkpoints.md.

A cell is a "pack" dict (``ClusterRun._pack`` plus ``parent`` and ``birth_time``)::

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
"""
from __future__ import annotations

import json
import os
import re
import sys
import zlib
from datetime import datetime, timezone
from pathlib import Path

import h5py
import numpy as np
from h5py import h5d, h5fd, h5p, h5s
from mpi4py import MPI

from hpccell.testhooks import disk_full

_MPI_LOR = MPI.LOR

SCHEMA_VERSION = 1
FORMAT = "hpccell-checkpoint"

_NAME = re.compile(r"^ckpt_(\d{8,})\.h5$")
_TMP = re.compile(r"^\.ckpt_(\d{8,})\.h5\.tmp$")
_FLOATS = ("age", "g", "lam", "mu", "birth_time")  # per-cell float64 scalars, CRC order
_INTS = ("phase", "parent")  # per-cell int64 scalars
_PACK_KEYS = frozenset(("id", "X", "x", "x_last", "tets", "tris", "sets") + _FLOATS + _INTS)
# keys read_meta adds to the run metadata: a meta dict may not use them
_RESERVED = frozenset(("schema_version", "n_ranks_written", "created_utc", "n_cells", "cell_id",
                       "centroid", "radius", "n_nodes"))
_BIG_TEXT = 16384  # str/JSON values longer than this (bytes) go to a uint8 dataset, not an attribute
_CHUNK_CELLS = 4096  # cells per read when a whole file is scanned (validate, export_npz)


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message names the file and the problem."""


class CheckpointWriteError(OSError):
    """A checkpoint that could not be written (a full disk, a quota, an I/O error), raised
    on every rank alike. Its temporary file is gone and the checkpoints before it are
    untouched; the message names the file, the reason, the space it needed and had, and
    the newest valid checkpoint left."""

    hpccell_agreed = True  # raised on every rank alike (hpccell.parallel.agreed)


def checkpoint_path(directory, step: int) -> Path:
    """``directory/ckpt_{step:08d}.h5``."""
    return Path(directory) / f"ckpt_{int(step):08d}.h5"


def parallel_io(comm) -> bool:
    """True when ``write``/``read_cells`` use h5py's mpio driver on this communicator
    (h5py built with MPI, which Debian's h5py is only when started under MPI, and more than
    one rank); otherwise rank 0 writes serially and readers open the file independently."""
    return comm is not None and comm.size > 1 and bool(h5py.get_config().mpi)


# -- rank-0 calls that never deadlock ------------------------------------------------------
def _on_root(comm, fn, *args):
    if comm is None or comm.size == 1:
        return fn(*args)
    from hpccell.parallel import on_root
    return on_root(comm, fn, *args)


def _raise_any(comm, err: str | None, cls=CheckpointError) -> None:
    """Collective. Raise ``cls`` on every rank when some rank has an error (the first one,
    by rank, so every rank raises the same message)."""
    errs = [err] if comm is None or comm.size == 1 else comm.allgather(err)
    first = next((e for e in errs if e), None)
    if first:
        from hpccell.parallel import agreed
        raise agreed(cls(first))


# -- packs ---------------------------------------------------------------------------------
def _f8(a, shape_tail, what) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype="<f8")
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail:
        raise ValueError(f"{what}: shape {a.shape}, expected (n, {', '.join(map(str, shape_tail))})")
    return a


def _idx(a, n_nodes, ncols, what) -> np.ndarray:
    a = np.asarray(a)
    if a.size and a.dtype.kind not in "iu":
        raise ValueError(f"{what}: integer indices expected, got dtype {a.dtype}")
    a = np.ascontiguousarray(a, dtype="<i8")
    if ncols is None:
        a = a.reshape(-1) if a.ndim == 1 or a.size == 0 else a
        if a.ndim != 1:
            raise ValueError(f"{what}: shape {a.shape}, expected (s,)")
    else:
        if a.size == 0:
            a = a.reshape(0, ncols)
        if a.ndim != 2 or a.shape[1] != ncols:
            raise ValueError(f"{what}: shape {a.shape}, expected (m, {ncols})")
    if a.size and (a.min() < 0 or a.max() >= n_nodes):
        raise ValueError(f"{what}: node index out of range [0, {n_nodes})")
    return a


def _set_name_ok(name) -> bool:
    return isinstance(name, str) and name not in ("", ".", "..") and "/" not in name


def normalise_pack(p: dict) -> dict:
    """The pack in the stored dtypes (float64/int64, C order), ``parent``/``birth_time``
    defaulted to -1/0.0; ValueError naming the cell for anything the schema cannot hold."""
    try:
        cid = int(p["id"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"pack without an integer 'id': {exc}") from None
    what = f"cell {cid}"
    extra = set(p) - _PACK_KEYS
    if extra:
        raise ValueError(f"{what}: unknown pack key(s) {sorted(extra)} (schema {SCHEMA_VERSION} stores "
                         f"{sorted(_PACK_KEYS)}; extend hpccell/checkpoint.py and bump SCHEMA_VERSION)")
    X = _f8(p["X"], (3,), f"{what} X")
    n = len(X)
    x = _f8(p["x"], (3,), f"{what} x")
    if x.shape != X.shape:
        raise ValueError(f"{what}: x has {len(x)} nodes, X has {n}")
    xl = p.get("x_last")
    if xl is not None:
        xl = _f8(xl, (3,), f"{what} x_last")
        if xl.shape != X.shape:
            raise ValueError(f"{what}: x_last has {len(xl)} nodes, X has {n}")
    sets = {}
    for k, v in (p.get("sets") or {}).items():
        if not _set_name_ok(k):
            raise ValueError(f"{what}: node set name {k!r} (a non-empty str without '/')")
        sets[k] = _idx(v, n, None, f"{what} set {k!r}")
    out = {"id": cid, "X": X, "x": x, "x_last": xl, "tets": _idx(p["tets"], n, 4, f"{what} tets"),
           "tris": _idx(p["tris"], n, 3, f"{what} tris"), "sets": dict(sorted(sets.items()))}
    defaults = {"parent": -1, "birth_time": 0.0}
    for k in _FLOATS:
        out[k] = float(p[k] if k in p or k not in defaults else defaults[k])
    for k in _INTS:
        out[k] = int(p[k] if k in p or k not in defaults else defaults[k])
    return out


def cell_crc(p: dict) -> int:
    """CRC32 of a normalised pack (the byte sequence is documented in docs/checkpoints.md)."""
    has = p["x_last"] is not None
    c = zlib.crc32(np.array([p["id"], p["phase"], p["parent"], int(has), len(p["X"]), len(p["tets"]),
                             len(p["tris"])], "<i8").tobytes())
    c = zlib.crc32(np.array([p[k] for k in _FLOATS], "<f8").tobytes(), c)
    for a in (p["X"], p["x"]) + ((p["x_last"],) if has else ()) + (p["tets"], p["tris"]):
        c = zlib.crc32(np.ascontiguousarray(a).tobytes(), c)
    for k in sorted(p["sets"]):
        v = p["sets"][k]
        c = zlib.crc32(k.encode() + b"\0" + np.array([len(v)], "<i8").tobytes() + v.tobytes(), c)
    return c & 0xFFFFFFFF


def _geometry(x: np.ndarray) -> tuple[np.ndarray, float]:
    if len(x) == 0:
        return np.zeros(3), 0.0
    c = x.mean(axis=0)
    return c, float(np.sqrt(((x - c) ** 2).sum(axis=1).max()))


# -- run metadata --------------------------------------------------------------------------
def _json_default(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"{type(v).__name__} is not JSON serialisable")


def _encode_meta(meta: dict, step: int) -> dict:
    """{key: (tag, value)} with value the stored form: int, float, bool, None, str, JSON
    text (tag 'json') or a native-endian C-order array (tag 'array')."""
    if not isinstance(meta, dict):
        raise TypeError(f"meta must be a dict, got {type(meta).__name__}")
    out = {}
    for k, v in meta.items():
        if not isinstance(k, str) or not _set_name_ok(k) or k.startswith("_"):
            raise ValueError(f"meta key {k!r}: a non-empty str without '/' and not starting with '_'")
        if k in _RESERVED:
            raise ValueError(f"meta key {k!r} is reserved (read_meta returns it from the file)")
        if v is None:
            out[k] = ("none", None)
        elif isinstance(v, (bool, np.bool_)):
            out[k] = ("bool", bool(v))
        elif isinstance(v, (int, np.integer)):
            if not -2**63 <= int(v) < 2**63:
                raise ValueError(f"meta {k!r}: integer {v} does not fit int64")
            out[k] = ("int", int(v))
        elif isinstance(v, (float, np.floating)):
            out[k] = ("float", float(v))
        elif isinstance(v, str):
            out[k] = ("str", v)
        elif isinstance(v, np.ndarray):
            if v.dtype.kind not in "biuf":
                raise TypeError(f"meta {k!r}: array dtype {v.dtype} (bool, int, uint or float only)")
            out[k] = ("array", np.array(v, v.dtype.newbyteorder("="), order="C"))  # ascontiguousarray makes 0-d 1-d
        elif isinstance(v, (list, tuple, dict)):
            try:
                text = json.dumps(v, default=_json_default, sort_keys=True, allow_nan=True)
            except (TypeError, ValueError) as exc:
                raise TypeError(f"meta {k!r}: not JSON serialisable ({exc})") from None
            out[k] = ("json", text)
        else:
            raise TypeError(f"meta {k!r}: unsupported type {type(v).__name__}")
    if "step" in out and out["step"] != ("int", int(step)):
        raise ValueError(f"meta 'step' = {meta['step']!r} differs from the step argument {step}")
    if "code_version" in out and out["code_version"][0] != "str":
        raise ValueError("meta 'code_version' must be a str")
    return out


def _meta_crc(enc: dict, step: int, n_cells: int) -> int:
    c = zlib.crc32(np.array([step, n_cells], "<i8").tobytes())
    for k in sorted(enc):
        tag, v = enc[k]
        c = zlib.crc32(k.encode() + b"\0" + tag.encode() + b"\0", c)
        if tag == "int":
            b = np.array([v], "<i8").tobytes()
        elif tag == "float":
            b = np.array([v], "<f8").tobytes()
        elif tag == "bool":
            b = b"\1" if v else b"\0"
        elif tag == "none":
            b = b""
        elif tag in ("str", "json"):
            b = v.encode()
        else:  # array
            b = (v.dtype.newbyteorder("<").str.encode() + b"\0" + np.array(v.shape, "<i8").tobytes()
                 + np.ascontiguousarray(v, v.dtype.newbyteorder("<")).tobytes())
        c = zlib.crc32(b, c)
    return c & 0xFFFFFFFF


def _decode_value(tag, v):
    if tag == "json":
        return json.loads(v)
    if tag == "array":
        return np.array(v)
    return v


def _index_crc(ids, node_ptr, tet_ptr, tri_ptr, centroid, radius, crc) -> int:
    c = 0
    for a, dt in ((ids, "<i8"), (node_ptr, "<i8"), (tet_ptr, "<i8"), (tri_ptr, "<i8"), (centroid, "<f8"),
                  (radius, "<f8"), (crc, "<u4")):
        c = zlib.crc32(np.ascontiguousarray(a, dt).tobytes(), c)
    return c & 0xFFFFFFFF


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


# -- writing -------------------------------------------------------------------------------
def _write_body(f, lay, rng, enc, header, dxpl, is_root) -> None:
    """Create every object of the file and write this rank's part: the cells ``rng``
    (the id-order range lay["lo"]:lay["hi"]) and, on the root, the run group."""
    n = lay["n"]
    for k, v in header.items():
        f.attrs[k] = v
    run = f.create_group("run")
    cells = f.create_group("cells")
    nodes = f.create_group("nodes")
    sets = f.create_group("sets")
    types, run_data = {}, []
    for k in sorted(enc):
        tag, v = enc[k]
        types[k] = tag
        if tag in ("int", "float") or (tag in ("str", "json") and len(v.encode()) <= _BIG_TEXT):
            run.attrs[k] = v
        elif tag == "bool":
            run.attrs[k] = np.int8(v)
        elif tag != "none":
            data = np.frombuffer(v.encode(), np.uint8) if tag in ("str", "json") else v
            run_data.append((_create(run, k, data.shape, data.dtype), data))
    run.attrs["_types"] = json.dumps(types, sort_keys=True)
    if is_root:
        for d, data in run_data:
            if data.size:
                d[...] = data

    lo = lay["lo"]
    cat = lambda arrs, shape: np.concatenate(arrs) if arrs else np.empty(shape)  # noqa: E731
    per_cell = {"id": ("<i8", [p["id"] for p in rng]), "has_x_last": ("u1", [p["x_last"] is not None for p in rng]),
                "centroid": ("<f8", lay["centroid"].reshape(-1, 3)), "radius": ("<f8", lay["radius"]),
                "crc32": ("<u4", lay["crc"])}
    per_cell.update({k: ("<f8", [p[k] for p in rng]) for k in _FLOATS})
    per_cell.update({k: ("<i8", [p[k] for p in rng]) for k in _INTS})
    for k, (dt, v) in per_cell.items():
        _put(_create(cells, k, (n, 3) if k == "centroid" else (n,), dt), lo,
             np.asarray(v, dt).reshape((-1, 3) if k == "centroid" else (-1,)), dxpl)

    def ptr(group, name, ends):  # entries lo+1..hi (the root also writes entry 0)
        d = _create(group, name, (n + 1,), "<i8")
        _put(d, 0, np.concatenate([[0], ends]), dxpl) if is_root else _put(d, lo + 1, ends, dxpl)

    ptr(cells, "node_ptr", lay["node_ends"])
    ptr(cells, "tet_ptr", lay["tet_ends"])
    ptr(cells, "tri_ptr", lay["tri_ends"])
    (N, M, K), (n0, m0, k0) = lay["totals"][:3], lay["offsets"][:3]
    _put(_create(nodes, "X", (N, 3), "<f8"), n0, cat([p["X"] for p in rng], (0, 3)), dxpl)
    _put(_create(nodes, "x", (N, 3), "<f8"), n0, cat([p["x"] for p in rng], (0, 3)), dxpl)
    _put(_create(nodes, "x_last", (N, 3), "<f8"), n0,
         cat([p["x_last"] if p["x_last"] is not None else np.full(p["X"].shape, np.nan) for p in rng], (0, 3)), dxpl)
    _put(_create(f, "tets", (M, 4), "<i4"), m0, cat([p["tets"] for p in rng], (0, 4)), dxpl)
    _put(_create(f, "tris", (K, 3), "<i4"), k0, cat([p["tris"] for p in rng], (0, 3)), dxpl)
    for j, name in enumerate(lay["set_names"]):
        g = sets.create_group(name)
        have = [name in p["sets"] for p in rng]
        ptr(g, "ptr", lay["set_ends"][j])
        _put(_create(g, "present", (n,), "u1"), lo, np.asarray(have, np.uint8), dxpl)
        _put(_create(g, "idx", (int(lay["totals"][3 + j]),), "<i4"), int(lay["offsets"][3 + j]),
             cat([p["sets"][name] for p in rng if name in p["sets"]], (0,)), dxpl)


def _fsync(path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _layout(comm, mine: list[dict], writers: int) -> tuple[dict, list[dict]]:
    """Collective. Order every cell by id, split the order into ``writers`` contiguous
    ranges balanced by nodes, move each cell to the rank of its range; the layout of this
    rank's range (offsets into every dataset) and its cells, in id order."""
    size = 1 if comm is None else comm.size
    rank = 0 if comm is None else comm.rank
    ids_l = np.array([p["id"] for p in mine], np.int64)
    nn_l = np.array([len(p["X"]) for p in mine], np.int64)
    allg = [(ids_l, nn_l)] if size == 1 else comm.allgather((ids_l, nn_l))
    ids = np.concatenate([q[0] for q in allg])
    order = np.argsort(ids, kind="stable")
    sids = ids[order]
    dup = np.flatnonzero(np.diff(sids) == 0)
    if len(dup):  # every rank sees the same, so every rank raises the same
        owner = np.concatenate([np.full(len(q[0]), r) for r, q in enumerate(allg)])[order]
        i = dup[0]
        raise ValueError(f"cell id {sids[i]} given twice (ranks {owner[i]} and {owner[i + 1]})")
    n = len(ids)
    bounds = _split(np.concatenate([q[1] for q in allg])[order], writers)
    pos = np.empty(n, np.int64)
    pos[order] = np.arange(n)
    start = sum(len(q[0]) for q in allg[:rank])
    dest = np.searchsorted(bounds, pos[start:start + len(mine)], side="right") - 1
    send = [[] for _ in range(size)]
    for p, d in zip(mine, dest):
        send[int(d)].append(p)
    rng = sorted((p for q in _exchange(comm, send) for p in q), key=lambda p: p["id"])
    lo, hi = (int(bounds[rank]), int(bounds[rank + 1])) if rank < writers else (n, n)
    assert len(rng) == hi - lo
    names_l = sorted({k for p in rng for k in p["sets"]})
    names = sorted({k for q in ([names_l] if size == 1 else comm.allgather(names_l)) for k in q})
    counts = np.array([[len(p["X"]), len(p["tets"]), len(p["tris"])] + [len(p["sets"].get(k, ())) for k in names]
                       for p in rng], np.int64).reshape(len(rng), 3 + len(names))
    sums = counts.sum(axis=0)
    allsums = np.array([sums] if size == 1 else comm.allgather(sums)).reshape(size, -1)
    offsets = allsums[:rank].sum(axis=0)
    ends = offsets + np.cumsum(counts, axis=0)
    geo = [_geometry(p["x"]) for p in rng]
    lay = {"n": n, "lo": lo, "hi": hi, "set_names": names, "totals": allsums.sum(axis=0), "offsets": offsets,
           "node_ends": ends[:, 0], "tet_ends": ends[:, 1], "tri_ends": ends[:, 2],
           "set_ends": [ends[:, 3 + j] for j in range(len(names))],
           "centroid": np.array([c for c, _ in geo], np.float64).reshape(-1, 3),
           "radius": np.array([r for _, r in geo], np.float64), "crc": np.array([cell_crc(p) for p in rng], np.uint32)}
    return lay, rng


def write(directory, comm, step: int, meta: dict, packs: list[dict], keep: int | None = 3) -> Path:
    """Collective. Write the cells ``packs`` (this rank's own; ranks owning none pass [])
    and the run metadata ``meta`` (rank 0's is used) to ``directory/ckpt_{step:08d}.h5``.

    The cells are ordered by id and the order cut into one contiguous range per rank
    (balanced by nodes); each cell travels to the rank of its range, which writes it (one
    contiguous block per dataset, collective mpio writes). Without parallel h5py, rank 0
    holds the one range and writes alone.

    The file is written under a temporary name in ``directory`` (made if missing), flagged
    complete as the last write, flushed and closed, then renamed by rank 0 and the
    directory fsynced: a crash leaves at most a partial temporary file. Afterwards rank 0
    deletes every checkpoint of the directory except the newest ``keep`` valid ones (by
    step; the one just written always stays; validity here = header and metadata checks)
    and stale temporary files; ``keep=None`` keeps all. Returns the final path.

    ValueError/TypeError (on every rank) for packs or metadata the schema cannot hold,
    including a cell id given twice.
    """
    step = int(step)
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    if keep is not None and int(keep) < 1:
        raise ValueError(f"keep must be >= 1 or None, got {keep}")
    directory = Path(directory)
    mine = _checked_packs(comm, packs)
    enc, code, created = _on_root(comm, _prepare, directory, meta, step)
    final = checkpoint_path(directory, step)
    _check_space(comm, directory, final, mine, enc)
    par = parallel_io(comm)
    lay, rng = _layout(comm, mine, (1 if comm is None else comm.size) if par else 1)
    header = _header(comm, lay, rng, enc, step, code, created)
    tmp = directory / f".{final.name}.tmp"
    if par:
        _write_parallel(comm, tmp, lay, rng, enc, header, directory, final)

    def finish():
        if not par:
            _write_file(tmp, lay, rng, enc, header, None, True)
        _fsync(tmp)
        os.replace(tmp, final)
        _fsync(directory)  # the rename itself
        _rotate(directory, final, keep)
        return final

    try:
        return _on_root(comm, finish)
    except OSError as exc:  # raised on every rank alike (on_root broadcasts it)
        raise _write_failure(comm, directory, final, tmp, exc) from None


def _checked_packs(comm, packs: list[dict]) -> list[dict]:
    """Collective. The packs in the schema's form; ValueError on every rank when some
    rank's cannot be."""
    err, mine = None, []
    try:
        mine = [normalise_pack(p) for p in packs]
    except (ValueError, TypeError, KeyError) as exc:
        err = f"{type(exc).__name__}: {exc}"
    _raise_any(comm, err, ValueError)
    return mine


def _prepare(directory: Path, meta: dict, step: int) -> tuple:
    """Rank 0: the directory made; the encoded metadata, the code version, the time."""
    directory.mkdir(parents=True, exist_ok=True)
    enc = _encode_meta(meta, step)
    from hpccell import __version__
    code = enc["code_version"][1] if "code_version" in enc else __version__
    return enc, code, datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def _header(comm, lay: dict, rng: list[dict], enc: dict, step: int, code: str, created: str) -> dict:
    """Collective. The file's header attributes, with the metadata's CRC and the index's
    (which needs every cell's index entries in id order: gathered to rank 0)."""
    size = 1 if comm is None else comm.size
    n = lay["n"]
    mine_ix = (np.array([p["id"] for p in rng], np.int64), lay["node_ends"], lay["tet_ends"], lay["tri_ends"],
               lay["centroid"], lay["radius"], lay["crc"])
    allix = [mine_ix] if size == 1 else comm.gather(mine_ix, root=0)
    icrc = None
    if comm is None or comm.rank == 0:
        cols = [np.concatenate([q[j] for q in allix]) for j in range(7)]
        for j in (1, 2, 3):
            cols[j] = np.concatenate([[0], cols[j]])
        icrc = _index_crc(*cols)
    if size > 1:
        icrc = comm.bcast(icrc, root=0)
    return {"format": FORMAT, "schema_version": SCHEMA_VERSION, "n_ranks_written": size, "code_version": code,
            "created_utc": created, "step": step, "n_cells": n, "meta_crc32": np.uint32(_meta_crc(enc, step, n)),
            "index_crc32": np.uint32(icrc)}


def _write_file(tmp: Path, lay, rng, enc, header, dxpl, root: bool, comm=None) -> None:
    """Write the body, then flag the file complete (its last write); mpio when comm is given."""
    kw = {"driver": "mpio", "comm": comm} if comm is not None else {}
    with h5py.File(tmp, "w", **kw) as f:
        _write_body(f, lay, rng, enc, header, dxpl, root)
        f.flush()
        f.attrs["complete"] = np.int8(1)


def _write_parallel(comm, tmp: Path, lay, rng, enc, header, directory: Path, final: Path) -> None:
    """Collective. Every rank writes its range (collective MPI-IO); a failure on any rank
    is raised on all (the temporary file removed)."""
    failed = None
    try:
        _write_file(tmp, lay, rng, enc, header, _collective_dxpl(), comm.rank == 0, comm)
    except (OSError, RuntimeError) as exc:  # the MPI-IO write failed (on every rank, it is collective)
        failed = exc
    if comm.allreduce(failed is not None, op=_MPI_LOR):
        raise _write_failure(comm, directory, final, tmp, failed)
    comm.Barrier()


#: a checkpoint's HDF5 overhead beyond its arrays and metadata (headers, attributes, B-trees)
_OVERHEAD_BYTES = 16 * 1024


def _check_space(comm, directory: Path, final: Path, mine: list, enc: dict) -> None:
    """Collective. Refuse, before HDF5 writes anything, a checkpoint the directory's file
    system has no room for: its arrays and metadata, plus 10 % and the format's overhead
    (an HDF5 write that fails half-way leaves the library in a state that crashes the
    process). A quota the free space does not show is caught when the write fails."""
    import shutil
    arrays = sum(v.nbytes for p in mine for v in p.values() if isinstance(v, np.ndarray))
    arrays = arrays if comm is None or comm.size == 1 else comm.allreduce(arrays)

    def check():
        meta = sum(v.nbytes if isinstance(v, np.ndarray) else len(str(v)) for _, v in enc.values())
        need = int(1.1 * (arrays + meta)) + _OVERHEAD_BYTES
        free = shutil.disk_usage(directory).free
        if disk_full("checkpoint"):  # the test hook HPCCELL_TEST_DISK_FULL=checkpoint:N
            free = 0
        return None if free >= need else (need, free)

    short = _on_root(comm, check)
    if short is not None:
        raise CheckpointWriteError(f"checkpoint {final} not written: no space left on device (it needs about "
                                   f"{short[0] / 1e6:.2f} MB, {short[1] / 1e6:.2f} MB free in {directory}); "
                                   f"{_what_is_left(_on_root(comm, latest, directory))}")


def _what_is_left(prev: Path | None) -> str:
    return f"the last valid checkpoint is {prev}" if prev is not None else "no valid checkpoint is left"


def _write_failure(comm, directory: Path, final: Path, tmp: Path, exc) -> CheckpointWriteError:
    """Collective. Remove the temporary file of a failed write (rank 0) and word the
    error: the file, the reason, the free space against the newest checkpoint's size (what
    the next one needs, about), and the newest valid checkpoint left."""
    def clean():
        import shutil
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        prev = latest(directory)
        free = shutil.disk_usage(directory).free
        return prev, (prev.stat().st_size if prev is not None else None), free

    prev, size, free = _on_root(comm, clean)
    reason = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
    if isinstance(exc, OSError) and exc.errno is None and "write failed" in str(exc):
        reason = f"{exc} (a full disk or quota, or an I/O error)"
    need = f"; the last one took {size / 1e6:.2f} MB" if size else ""
    return CheckpointWriteError(f"checkpoint {final} not written: {reason} ({free / 1e6:.2f} MB free in "
                                f"{directory}{need}); {_what_is_left(prev)}")


def _listing(directory) -> list[tuple[int, Path]]:
    """Checkpoint files of a directory, newest (highest step) first."""
    out = []
    for p in Path(directory).iterdir() if Path(directory).is_dir() else ():
        m = _NAME.match(p.name)
        if m and p.is_file():
            out.append((int(m.group(1)), p))
    return sorted(out, reverse=True)


def _rotate(directory, final: Path, keep: int | None) -> None:
    """Rank 0: delete stale temporary files and all checkpoints but the newest ``keep``
    valid ones (by step, header and metadata checks; ``final`` always stays)."""
    kept = [final]
    for _, p in _listing(directory) if keep is not None else ():
        if p == final:
            continue
        if len(kept) < keep:
            try:
                _read_header(p)
                kept.append(p)
                continue
            except CheckpointError:
                pass
        p.unlink(missing_ok=True)
    for p in Path(directory).iterdir():
        if _TMP.match(p.name):
            p.unlink(missing_ok=True)


# -- reading -------------------------------------------------------------------------------
def _open(path, comm=None):
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such file")
    try:
        if parallel_io(comm):
            return h5py.File(path, "r", driver="mpio", comm=comm)
        return h5py.File(path, "r")
    except OSError as exc:
        raise CheckpointError(f"{path}: not a readable HDF5 file, or truncated ({exc})") from None


def _check_header(path, f) -> dict:
    a = f.attrs
    if a.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an hpccell checkpoint (format attribute {a.get('format')!r})")
    version = int(a.get("schema_version", -1))
    if version > SCHEMA_VERSION:
        raise CheckpointError(f"{path}: written by a newer hpccell, schema {version} > {SCHEMA_VERSION}; "
                              "upgrade hpccell")
    if version < 1:
        raise CheckpointError(f"{path}: bad schema_version {version}")
    if int(a.get("complete", 0)) != 1:
        raise CheckpointError(f"{path}: incomplete (no 'complete' flag: the write was interrupted)")
    return {"schema_version": version, "n_ranks_written": int(a["n_ranks_written"]),
            "code_version": str(a["code_version"]), "created_utc": str(a["created_utc"]),
            "step": int(a["step"]), "n_cells": int(a["n_cells"])}


def _read_run(path, f, h) -> dict:
    run = f["run"]
    types = json.loads(run.attrs["_types"])
    enc = {}
    for k, tag in types.items():
        if tag == "none":
            v = None
        elif k in run.attrs:
            v = run.attrs[k]
            v = {"int": int, "float": float, "bool": bool, "str": str, "json": str}[tag](v)
        else:
            d = run[k]
            v = d[()] if d.size else np.empty(d.shape, d.dtype)
            if tag in ("str", "json"):
                v = np.asarray(v, np.uint8).tobytes().decode()
            else:
                v = np.asarray(v)
        enc[k] = (tag, v)
    if _meta_crc(enc, h["step"], h["n_cells"]) != int(f.attrs["meta_crc32"]):
        raise CheckpointError(f"{path}: run metadata CRC mismatch (the file is corrupted)")
    return {k: _decode_value(tag, v) for k, (tag, v) in enc.items()}


def _read_index(path, f, h) -> dict:
    c = f["cells"]
    ix = {k: c[k][...] for k in ("id", "node_ptr", "tet_ptr", "tri_ptr", "centroid", "radius", "crc32")}
    if _index_crc(*(ix[k] for k in ("id", "node_ptr", "tet_ptr", "tri_ptr", "centroid", "radius", "crc32"))) \
            != int(f.attrs["index_crc32"]):
        raise CheckpointError(f"{path}: cell index CRC mismatch (the file is corrupted)")
    if len(ix["id"]) != h["n_cells"] or (len(ix["id"]) > 1 and (np.diff(ix["id"]) <= 0).any()):
        raise CheckpointError(f"{path}: bad cell index")
    return ix


def _guard(path, fn):
    """Run fn, turning anything but a CheckpointError into one naming the file."""
    try:
        return fn()
    except CheckpointError:
        raise
    except Exception as exc:  # noqa: BLE001 - a damaged file can fail anywhere in h5py
        raise CheckpointError(f"{path}: unreadable ({type(exc).__name__}: {exc})") from None


def _read_header(path) -> tuple[dict, dict]:
    """Serial. (header, run metadata) after the header and metadata checks."""
    def go():
        with _open(path) as f:
            h = _check_header(path, f)
            return h, _read_run(path, f, h)
    return _guard(path, go)


def _read_meta_serial(path) -> dict:
    def go():
        with _open(path) as f:
            h = _check_header(path, f)
            meta = _read_run(path, f, h)
            ix = _read_index(path, f, h)
        out = dict(meta)
        out.setdefault("step", h["step"])
        out.update(h)
        out.update(cell_id=ix["id"], centroid=ix["centroid"], radius=ix["radius"],
                   n_nodes=np.diff(ix["node_ptr"]))
        return out
    return _guard(path, go)


def read_meta(path, comm=None) -> dict:
    """Collective when comm is given (rank 0 reads, every rank gets the result or the
    CheckpointError). The run metadata as written (see ``write``; ``step`` added when the
    dict had none) plus ``schema_version``, ``n_ranks_written``, ``code_version``,
    ``created_utc``, ``n_cells`` and the per-cell index: ``cell_id`` (sorted), ``centroid``
    (n,3), ``radius`` (n,) (bounding radius of x about the centroid), ``n_nodes`` (n,).

    CheckpointError for a file that is missing, not HDF5 or truncated, not a checkpoint,
    incomplete, of a newer schema, or whose metadata or index CRC does not match.
    """
    return _on_root(comm, _read_meta_serial, Path(path))


def _plan(path) -> dict:
    """Serial. The header, metadata and index checks; the cell ids and node pointers that
    every reader needs to split the file."""
    def go():
        with _open(path) as f:
            h = _check_header(path, f)
            _read_run(path, f, h)
            ix = _read_index(path, f, h)
            return {"ids": ix["id"], "node_ptr": ix["node_ptr"]}
    return _guard(path, go)


def _read_span(path, f, a: int, b: int, wanted, dxpl) -> tuple[dict, str | None]:
    """The cells a:b of the id order, as {position: pack} for the positions ``wanted``,
    each CRC-checked; (packs, first error). Collective when dxpl is: every rank makes the
    same sequence of reads, a bad pointer only empties this rank's selection."""
    err = None
    c = f["cells"]
    m = b - a

    def rows(dset, ptr):  # the rows of cells a:b, from their pointer entries
        nonlocal err
        s, e = (int(ptr[0]), int(ptr[-1])) if len(ptr) else (0, 0)
        if len(ptr) and ((np.diff(ptr) < 0).any() or s < 0 or e > dset.shape[0]):
            err = err or f"{path}: bad pointers in {dset.name} (the file is corrupted)"
            s = e = 0
        return _get(dset, s, e - s, dxpl), (ptr - s if len(ptr) else ptr)

    col = {k: _get(c[k], a, m, dxpl) for k in ("id", "has_x_last", "crc32") + _FLOATS + _INTS}
    ptr = {k: _get(c[k], a, m + 1 if m else 0, dxpl) for k in ("node_ptr", "tet_ptr", "tri_ptr")}
    X, nptr = rows(f["nodes/X"], ptr["node_ptr"])
    x, _ = rows(f["nodes/x"], ptr["node_ptr"])
    xl, _ = rows(f["nodes/x_last"], ptr["node_ptr"])
    tets, tptr = rows(f["tets"], ptr["tet_ptr"])
    tris, rptr = rows(f["tris"], ptr["tri_ptr"])
    sets = {}
    for name in sorted(f["sets"]):
        g = f["sets"][name]
        present = _get(g["present"], a, m, dxpl)
        sets[name] = (present,) + rows(g["idx"], _get(g["ptr"], a, m + 1 if m else 0, dxpl))
    if err:
        return {}, err
    out = {}
    try:
        for p in np.asarray(wanted, np.int64):
            i = int(p) - a
            pk = {"id": int(col["id"][i]), "X": X[nptr[i]:nptr[i + 1]].copy(), "x": x[nptr[i]:nptr[i + 1]].copy(),
                  "x_last": xl[nptr[i]:nptr[i + 1]].copy() if col["has_x_last"][i] else None,
                  "tets": tets[tptr[i]:tptr[i + 1]].astype(np.int64),
                  "tris": tris[rptr[i]:rptr[i + 1]].astype(np.int64),
                  "sets": {name: v[sp[i]:sp[i + 1]].astype(np.int64) for name, (pr, v, sp) in sets.items() if pr[i]}}
            pk.update({k: float(col[k][i]) for k in _FLOATS})
            pk.update({k: int(col[k][i]) for k in _INTS})
            if cell_crc(pk) != int(col["crc32"][i]):
                return {}, f"{path}: cell {pk['id']}: CRC mismatch (the file is corrupted)"
            out[int(p)] = pk
    except Exception as exc:  # noqa: BLE001 - a damaged file can fail anywhere
        return {}, f"{path}: unreadable ({type(exc).__name__}: {exc})"
    return out, None


def read_cells(path, comm, ids) -> list[dict]:
    """Collective. The packs of cell ``ids`` (this rank's own list, maybe empty; any
    distribution over the ranks, duplicates allowed) in the order of ``ids``, each
    verified against its CRC32; ``parent`` and ``birth_time`` included, ``x_last`` None
    when the cell had none.

    The file is cut into one contiguous id-order range per rank (balanced by nodes); each
    rank reads the span of its range that some rank asked for (one block per dataset,
    collective mpio reads; independent serial opens without parallel h5py), checks the
    CRCs and sends each cell to the ranks that asked for it.

    CheckpointError on every rank for a bad file (as ``read_meta``), a cell whose CRC does
    not match (naming the file and the cell id) or an id not in the checkpoint.
    """
    path = Path(path)
    size = 1 if comm is None else comm.size
    rank = 0 if comm is None else comm.rank
    plan = _on_root(comm, _plan, path)
    pid = plan["ids"]
    ids = np.asarray(ids, np.int64).reshape(-1)
    want = np.unique(ids)
    where = np.searchsorted(pid, want)
    bad = (where >= len(pid)) | (pid[np.minimum(where, max(len(pid) - 1, 0))] != want) if len(pid) else \
        np.ones(len(want), bool)
    _raise_any(comm, f"{path}: no cell(s) {want[bad][:10].tolist()} in this checkpoint" if bad.any() else None)
    bounds = _split(np.diff(plan["node_ptr"]), size)
    dest = np.searchsorted(bounds, where, side="right") - 1
    reqs = _exchange(comm, [where[dest == r] for r in range(size)])
    need = np.unique(np.concatenate(reqs)) if any(len(q) for q in reqs) else np.empty(0, np.int64)
    lo = int(bounds[rank])
    a, b = (int(need[0]), int(need[-1]) + 1) if len(need) else (lo, lo)
    got, err = {}, None
    try:
        f = _open(path, comm)
    except CheckpointError as exc:
        f, err = None, str(exc)
    _raise_any(comm, err)
    with f:
        try:
            got, err = _read_span(path, f, a, b, need, _collective_dxpl() if parallel_io(comm) else None)
        except Exception as exc:  # noqa: BLE001 - reported on every rank below
            err = f"{path}: unreadable ({type(exc).__name__}: {exc})"
    _raise_any(comm, err)
    back = _exchange(comm, [{int(p): got[int(p)] for p in q} for q in reqs])
    by_pos = {p: pk for q in back for p, pk in q.items()}
    out, seen = [], set()
    for p in np.searchsorted(pid, ids).tolist():
        out.append(_copy_pack(by_pos[p]) if p in seen else by_pos[p])
        seen.add(p)
    return out


def _copy_pack(p):
    q = dict(p, sets={k: v.copy() for k, v in p["sets"].items()})
    for k in ("X", "x", "tets", "tris"):
        q[k] = p[k].copy()
    q["x_last"] = None if p["x_last"] is None else p["x_last"].copy()
    return q


def _scan(path, fn=None) -> dict:
    """Serial. Full check: header, metadata, index, every cell's CRC; calls fn(packs) on
    each chunk of cells, in id order. Returns the header."""
    def go():
        plan = _plan(path)
        h = _read_header(path)[0]
        n = len(plan["ids"])
        with _open(path) as f:
            for a in range(0, n, _CHUNK_CELLS):
                b = min(n, a + _CHUNK_CELLS)
                packs, err = _read_span(path, f, a, b, np.arange(a, b), None)
                if err:
                    raise CheckpointError(err)
                if fn is not None:
                    fn([packs[p] for p in range(a, b)])
        return h
    return _guard(path, go)


def _validate_serial(path) -> tuple[bool, str]:
    try:
        h = _scan(path)
    except CheckpointError as exc:
        return False, str(exc)
    return True, f"{path}: valid (schema {h['schema_version']}, step {h['step']}, {h['n_cells']} cells)"


def validate(path, comm=None) -> tuple[bool, str]:
    """Collective when comm is given (rank 0 reads). (ok, message): the header, metadata
    and index checks of ``read_meta`` and every cell's CRC; never raises for a bad file."""
    return _on_root(comm, _validate_serial, Path(path))


def _latest_serial(directory):
    for _, p in _listing(directory):
        ok, why = _validate_serial(p)
        if ok:
            return p
        print(f"hpccell.checkpoint: skipping {p}: {why}", file=sys.stderr, flush=True)
    return None


def latest(directory, comm=None) -> Path | None:
    """Collective when comm is given (rank 0 looks). The valid checkpoint of ``directory``
    with the highest step, or None; invalid ones are skipped with a warning on stderr
    saying why, temporary files ignored."""
    return _on_root(comm, _latest_serial, Path(directory))


# -- tools ---------------------------------------------------------------------------------
def export_npz(path, npz_file) -> None:
    """Serial. Write ``npz_file`` with ``cell_id`` (sorted), ``node_offset`` (n_cells+1),
    ``x`` (current nodes, cell by cell in cell_id order), ``age``, ``g``, ``phase``
    (every cell CRC-checked first; CheckpointError for a bad file)."""
    chunks = []
    _scan(Path(path), chunks.extend)
    ids = np.array([p["id"] for p in chunks], np.int64)
    off = np.concatenate([[0], np.cumsum([len(p["x"]) for p in chunks])]).astype(np.int64)
    x = np.concatenate([p["x"] for p in chunks]) if chunks else np.empty((0, 3))
    np.savez(npz_file, cell_id=ids, node_offset=off, x=x, age=np.array([p["age"] for p in chunks], np.float64),
             g=np.array([p["g"] for p in chunks], np.float64), phase=np.array([p["phase"] for p in chunks], np.int64))


def scene_name(meta: dict) -> str | None:
    """``[scene] name`` of the scene TOML text in meta["scene"] (or "scene_toml")."""
    import tomllib
    for key in ("scene", "scene_toml"):
        text = meta.get(key)
        if isinstance(text, str):
            try:
                name = tomllib.loads(text).get("scene", {}).get("name")
            except tomllib.TOMLDecodeError:
                m = re.search(r'(?m)^\s*name\s*=\s*"([^"]*)"', text)
                name = m.group(1) if m else None
            if name is not None:
                return str(name)
    return None


def info(path) -> str:
    """Serial. A human-readable summary of a checkpoint (never raises for a bad file)."""
    path = Path(path)
    ok, why = _validate_serial(path)
    lines = [f"file:          {path}", f"valid:         {'yes' if ok else 'NO: ' + why}"]
    try:
        h, meta = _read_header(path)
    except CheckpointError:
        return "\n".join(lines)
    t = meta.get("time")
    lines += [f"schema:        {h['schema_version']} (this hpccell reads <= {SCHEMA_VERSION})",
              f"code version:  {h['code_version']}",
              f"time:          {t if t is not None else '-'}",
              f"step:          {h['step']}",
              f"cells:         {h['n_cells']}",
              f"written on:    {h['n_ranks_written']} rank(s)",
              f"scene:         {scene_name(meta) or '-'}",
              f"created (UTC): {h['created_utc']}"]
    return "\n".join(lines)
