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
        raise cls(first)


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


# -- low-level row I/O ---------------------------------------------------------------------
def _runs(pos: np.ndarray) -> list[tuple[int, int]]:
    """Sorted unique positions -> maximal runs [(start, stop)] of consecutive positions."""
    if len(pos) == 0:
        return []
    br = np.flatnonzero(np.diff(pos) != 1) + 1
    starts = np.concatenate([[0], br])
    stops = np.concatenate([br, [len(pos)]])
    return [(int(pos[a]), int(pos[b - 1]) + 1) for a, b in zip(starts, stops)]


def _row_blocks(runs, ptr=None) -> list[tuple[int, int]]:
    """Cell runs -> row blocks (start, count) of a dataset indexed by ``ptr`` (None: by cell)."""
    if ptr is None:
        return [(a, b - a) for a, b in runs]
    return [(int(ptr[a]), int(ptr[b] - ptr[a])) for a, b in runs]


def _space(dset, blocks):
    fs = dset.id.get_space()
    fs.select_none()
    rest = tuple(dset.shape[1:])
    for s, c in blocks:
        if c > 0:
            fs.select_hyperslab((s,) + (0,) * len(rest), (c,) + rest, op=h5s.SELECT_OR)
    return fs


def _put(dset, blocks, buf, dxpl) -> None:
    """Write ``buf`` (the rows of ``blocks``, concatenated) into dset. Collective when dxpl
    is collective: every rank calls it for every dataset, with its own (maybe no) rows."""
    if dset.size == 0:
        return  # same on every rank: HDF5 cannot select in an empty dataset
    buf = np.ascontiguousarray(buf, dset.dtype)
    if dxpl is None and buf.size == 0:
        return
    dset.id.write(h5s.create_simple(buf.shape), _space(dset, blocks), buf, dxpl=dxpl)


def _get(dset, blocks, dxpl) -> np.ndarray:
    """The rows of ``blocks`` of dset, concatenated (collective when dxpl is collective)."""
    rest = tuple(dset.shape[1:])
    buf = np.empty((sum(c for _, c in blocks),) + rest, dset.dtype)
    if dset.size == 0 or (dxpl is None and buf.size == 0):
        return buf
    dset.id.read(h5s.create_simple(buf.shape), _space(dset, blocks), buf, dxpl=dxpl)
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


# -- writing -------------------------------------------------------------------------------
def _local_index(packs):
    """Per-rank records: ids, int table (n_nodes, n_tets, n_tris, has_x_last), set sizes
    (-1: absent) over the rank's set names, and the root-only columns."""
    n = len(packs)
    ids = np.array([p["id"] for p in packs], np.int64)
    counts = np.array([[len(p["X"]), len(p["tets"]), len(p["tris"]), p["x_last"] is not None]
                       for p in packs], np.int64).reshape(n, 4)
    names = sorted({k for p in packs for k in p["sets"]})
    sizes = np.array([[len(p["sets"][k]) if k in p["sets"] else -1 for k in names] for p in packs],
                     np.int64).reshape(n, len(names))
    geo = [_geometry(p["x"]) for p in packs]
    floats = np.array([[p[k] for k in _FLOATS] + list(c) + [r] for p, (c, r) in zip(packs, geo)],
                      np.float64).reshape(n, len(_FLOATS) + 4)
    ints = np.array([[p[k] for k in _INTS] for p in packs], np.int64).reshape(n, len(_INTS))
    crc = np.array([cell_crc(p) for p in packs], np.uint32)
    return (ids, counts, names, sizes), (floats, ints, crc)


def _global_index(parts):
    """Every rank's (ids, counts, names, sizes) -> the global layout, cells by id."""
    ids = np.concatenate([q[0] for q in parts]) if parts else np.empty(0, np.int64)
    order = np.argsort(ids, kind="stable")
    sids = ids[order]
    dup = np.flatnonzero(np.diff(sids) == 0)
    if len(dup):
        owner = np.concatenate([np.full(len(q[0]), r) for r, q in enumerate(parts)])[order]
        i = dup[0]
        raise ValueError(f"cell id {sids[i]} given twice (ranks {owner[i]} and {owner[i + 1]})")
    counts = np.concatenate([q[1] for q in parts])[order]
    names = sorted({k for q in parts for k in q[2]})
    sizes = np.full((len(ids), len(names)), -1, np.int64)
    at = 0
    for q in parts:
        cols = [names.index(k) for k in q[2]]
        sizes[at:at + len(q[0]), cols] = q[3]
        at += len(q[0])
    sizes = sizes[order]
    ptr = lambda c: np.concatenate([[0], np.cumsum(c)]).astype(np.int64)  # noqa: E731
    rank_of = np.concatenate([np.full(len(q[0]), r, np.int64) for r, q in enumerate(parts)])
    pos = np.empty(len(ids), np.int64)
    pos[order] = np.arange(len(ids))
    starts = np.cumsum([0] + [len(q[0]) for q in parts])
    return {"ids": sids, "order": order, "rank_of": rank_of[order],
            "local_pos": [pos[starts[r]:starts[r + 1]] for r in range(len(parts))],
            "node_ptr": ptr(counts[:, 0]), "tet_ptr": ptr(counts[:, 1]), "tri_ptr": ptr(counts[:, 2]),
            "has_x_last": counts[:, 3].astype(np.uint8), "set_names": names,
            "set_present": (sizes >= 0).astype(np.uint8),
            "set_ptr": [ptr(np.maximum(sizes[:, j], 0)) for j in range(len(names))]}


def _write_body(f, G, packs, pos, root_cols, enc, header, dxpl, is_root) -> None:
    """Create every object and write this process's share: its cells' rows (``packs`` at
    global positions ``pos``) and, on the root, the per-cell and run tables."""
    n = len(G["ids"])
    N, M, K = int(G["node_ptr"][-1]), int(G["tet_ptr"][-1]), int(G["tri_ptr"][-1])
    for k, v in header.items():
        f.attrs[k] = v
    run = f.create_group("run")
    cells = f.create_group("cells")
    nodes = f.create_group("nodes")
    sets = f.create_group("sets")
    types = {}
    run_data = {}
    for k in sorted(enc):
        tag, v = enc[k]
        types[k] = tag
        if tag in ("int", "float", "str", "json") and not (tag in ("str", "json") and len(v.encode()) > _BIG_TEXT):
            run.attrs[k] = v
        elif tag == "bool":
            run.attrs[k] = np.int8(v)
        elif tag == "none":
            pass
        else:
            data = np.frombuffer(v.encode(), np.uint8) if tag in ("str", "json") else v
            run_data[k] = (_create(run, k, data.shape, data.dtype), data)
    run.attrs["_types"] = json.dumps(types, sort_keys=True)

    cd = {k: _create(cells, k, (n,), dt) for k, dt in
          [("id", "<i8"), ("has_x_last", "u1"), ("radius", "<f8"), ("crc32", "<u4")]
          + [(k, "<f8") for k in _FLOATS] + [(k, "<i8") for k in _INTS]}
    for k in ("node_ptr", "tet_ptr", "tri_ptr"):
        cd[k] = _create(cells, k, (n + 1,), "<i8")
    cd["centroid"] = _create(cells, "centroid", (n, 3), "<f8")
    nd = {k: _create(nodes, k, (N, 3), "<f8") for k in ("X", "x", "x_last")}
    tets = _create(f, "tets", (M, 4), "<i4")
    tris = _create(f, "tris", (K, 3), "<i4")
    sd = []
    for j, name in enumerate(G["set_names"]):
        g = sets.create_group(name)
        sd.append((name, _create(g, "ptr", (n + 1,), "<i8"), _create(g, "present", (n,), "u1"),
                   _create(g, "idx", (int(G["set_ptr"][j][-1]),), "<i4")))

    # the root: run datasets and the per-cell tables (independent writes)
    if is_root:
        for d, data in run_data.values():
            if data.size:
                d[...] = data
        floats, ints, crc = root_cols
        cols = {"id": G["ids"], "has_x_last": G["has_x_last"], "node_ptr": G["node_ptr"],
                "tet_ptr": G["tet_ptr"], "tri_ptr": G["tri_ptr"], "crc32": crc,
                "centroid": floats[:, len(_FLOATS):len(_FLOATS) + 3], "radius": floats[:, -1]}
        cols.update({k: floats[:, i] for i, k in enumerate(_FLOATS)})
        cols.update({k: ints[:, i] for i, k in enumerate(_INTS)})
        for k, v in cols.items():
            if len(v):
                cd[k][...] = v
        for j, (name, dptr, dpres, _) in enumerate(sd):
            dptr[...] = G["set_ptr"][j]
            if n:
                dpres[...] = G["set_present"][:, j]

    # every rank: its cells' rows, in global order (collective writes under mpio)
    o = np.argsort(pos, kind="stable")
    packs = [packs[i] for i in o]
    runs = _runs(np.asarray(pos)[o])
    nb = _row_blocks(runs, G["node_ptr"])
    cat = lambda arrs, shape: np.concatenate(arrs) if arrs else np.empty(shape)  # noqa: E731
    _put(nd["X"], nb, cat([p["X"] for p in packs], (0, 3)), dxpl)
    _put(nd["x"], nb, cat([p["x"] for p in packs], (0, 3)), dxpl)
    _put(nd["x_last"], nb, cat([p["x_last"] if p["x_last"] is not None else np.full(p["X"].shape, np.nan)
                                for p in packs], (0, 3)), dxpl)
    _put(tets, _row_blocks(runs, G["tet_ptr"]), cat([p["tets"] for p in packs], (0, 4)), dxpl)
    _put(tris, _row_blocks(runs, G["tri_ptr"]), cat([p["tris"] for p in packs], (0, 3)), dxpl)
    for j, (name, _, _, didx) in enumerate(sd):
        _put(didx, _row_blocks(runs, G["set_ptr"][j]),
             cat([p["sets"][name] for p in packs if name in p["sets"]], (0,)), dxpl)


def _fsync(path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write(directory, comm, step: int, meta: dict, packs: list[dict], keep: int | None = 3) -> Path:
    """Collective. Write the cells ``packs`` (this rank's own; ranks owning none pass [])
    and the run metadata ``meta`` (rank 0's is used) to ``directory/ckpt_{step:08d}.h5``.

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
    size = 1 if comm is None else comm.size
    rank = 0 if comm is None else comm.rank
    err, mine = None, None
    try:
        mine = [normalise_pack(p) for p in packs]
        index, root_cols = _local_index(mine)
    except (ValueError, TypeError, KeyError) as exc:
        err = f"{type(exc).__name__}: {exc}"
    _raise_any(comm, err, ValueError)

    def prepare():
        directory.mkdir(parents=True, exist_ok=True)
        enc = _encode_meta(meta, step)
        from hpccell import __version__
        code = enc["code_version"][1] if "code_version" in enc else __version__
        created = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
        return enc, code, created

    enc, code, created = _on_root(comm, prepare)
    par = parallel_io(comm)
    if par or size == 1:
        parts = [index] if size == 1 else comm.allgather(index)
        cols = [root_cols] if size == 1 else comm.gather(root_cols, root=0)
    else:  # h5py without MPI: rank 0 gathers the packs and writes alone
        got = comm.gather(mine, root=0)
        if rank == 0:
            mine = [p for q in got for p in q]
            index, root_cols = _local_index(mine)
        parts, cols = [index], [root_cols]
    try:
        G = _global_index(parts)
        err = None
    except ValueError as exc:
        err = str(exc)
    _raise_any(comm, err, ValueError)
    n = len(G["ids"])
    final = checkpoint_path(directory, step)
    tmp = directory / f".{final.name}.tmp"
    root_cols = None
    header = {"format": FORMAT, "schema_version": SCHEMA_VERSION, "n_ranks_written": size,
              "code_version": code, "created_utc": created, "step": step, "n_cells": n,
              "meta_crc32": np.uint32(_meta_crc(enc, step, n))}
    if rank == 0:
        floats = np.concatenate([c[0] for c in cols])[G["order"]]
        ints = np.concatenate([c[1] for c in cols])[G["order"]]
        crc = np.concatenate([c[2] for c in cols])[G["order"]]
        root_cols = (floats, ints, crc)
        header["index_crc32"] = np.uint32(_index_crc(G["ids"], G["node_ptr"], G["tet_ptr"], G["tri_ptr"],
                                                     floats[:, len(_FLOATS):len(_FLOATS) + 3], floats[:, -1], crc))
    if size > 1 and par:
        header["index_crc32"] = comm.bcast(header.get("index_crc32"), root=0)
        with h5py.File(tmp, "w", driver="mpio", comm=comm) as f:
            _write_body(f, G, mine, G["local_pos"][rank], root_cols, enc, header, _collective_dxpl(), rank == 0)
            f.flush()
            f.attrs["complete"] = np.int8(1)
        comm.Barrier()
    elif rank == 0:
        pass  # written below, inside _on_root's error handling

    def finish():
        if not par or size == 1:
            with h5py.File(tmp, "w") as f:
                _write_body(f, G, mine, G["local_pos"][0], root_cols, enc, header, None, True)
                f.flush()
                f.attrs["complete"] = np.int8(1)
        _fsync(tmp)
        os.replace(tmp, final)
        dfd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
        if keep is not None:
            _rotate(directory, final, int(keep))
        return final

    return _on_root(comm, finish)


def _listing(directory) -> list[tuple[int, Path]]:
    """Checkpoint files of a directory, newest (highest step) first."""
    out = []
    for p in Path(directory).iterdir() if Path(directory).is_dir() else ():
        m = _NAME.match(p.name)
        if m and p.is_file():
            out.append((int(m.group(1)), p))
    return sorted(out, reverse=True)


def _rotate(directory, final: Path, keep: int) -> None:
    kept = [final]
    for _, p in _listing(directory):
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
    """Serial. What every reader needs to locate cells: the header checks plus the small
    per-cell pointer arrays."""
    def go():
        with _open(path) as f:
            h = _check_header(path, f)
            _read_run(path, f, h)
            ix = _read_index(path, f, h)
            c = f["cells"]
            sets = {name: (g["ptr"][...], g["present"][...]) for name, g in f["sets"].items()}
            return {"ids": ix["id"], "node_ptr": ix["node_ptr"], "tet_ptr": ix["tet_ptr"], "tri_ptr": ix["tri_ptr"],
                    "has_x_last": c["has_x_last"][...], "sets": sets}
    return _guard(path, go)


def _read_positions(path, f, plan, pos, dxpl) -> tuple[list[dict], str | None]:
    """The packs at sorted unique global positions ``pos``, CRC-checked (collective when
    dxpl is). Returns (packs, error) so that a bad cell does not skip a collective read."""
    runs = _runs(np.asarray(pos, np.int64))
    cb = _row_blocks(runs)
    c = f["cells"]
    col = {k: _get(c[k], cb, dxpl) for k in _FLOATS + _INTS + ("crc32",)}
    nb = _row_blocks(runs, plan["node_ptr"])
    X, x, xl = (_get(f["nodes"][k], nb, dxpl) for k in ("X", "x", "x_last"))
    tets = _get(f["tets"], _row_blocks(runs, plan["tet_ptr"]), dxpl).astype(np.int64)
    tris = _get(f["tris"], _row_blocks(runs, plan["tri_ptr"]), dxpl).astype(np.int64)
    sets = {name: _get(f["sets"][name]["idx"], _row_blocks(runs, ptr), dxpl).astype(np.int64)
            for name, (ptr, _) in plan["sets"].items()}
    packs, err = [], None
    at = {"n": 0, "t": 0, "r": 0, **{name: 0 for name in sets}}
    for i, p in enumerate(np.asarray(pos, np.int64)):
        nn = int(plan["node_ptr"][p + 1] - plan["node_ptr"][p])
        nt = int(plan["tet_ptr"][p + 1] - plan["tet_ptr"][p])
        nr = int(plan["tri_ptr"][p + 1] - plan["tri_ptr"][p])
        sl = slice(at["n"], at["n"] + nn)
        pk = {"id": int(plan["ids"][p]), "X": X[sl].copy(), "x": x[sl].copy(),
              "x_last": xl[sl].copy() if plan["has_x_last"][p] else None,
              "tets": tets[at["t"]:at["t"] + nt], "tris": tris[at["r"]:at["r"] + nr], "sets": {}}
        at["n"] += nn
        at["t"] += nt
        at["r"] += nr
        for name, (ptr, present) in plan["sets"].items():
            ns = int(ptr[p + 1] - ptr[p])
            if present[p]:
                pk["sets"][name] = sets[name][at[name]:at[name] + ns]
            at[name] += ns
        for k in _FLOATS:
            pk[k] = float(col[k][i])
        for k in _INTS:
            pk[k] = int(col[k][i])
        if err is None and cell_crc(pk) != int(col["crc32"][i]):
            err = f"{path}: cell {pk['id']}: CRC mismatch (the file is corrupted)"
        packs.append(pk)
    return packs, err


def read_cells(path, comm, ids) -> list[dict]:
    """Collective. The packs of cell ``ids`` (this rank's own list, maybe empty; any
    distribution over the ranks, duplicates allowed) in the order of ``ids``, each
    verified against its CRC32; ``parent`` and ``birth_time`` included, ``x_last`` None
    when the cell had none.

    CheckpointError on every rank for a bad file (as ``read_meta``), a cell whose CRC does
    not match (naming the file and the cell id) or an id not in the checkpoint.
    """
    path = Path(path)
    plan = _on_root(comm, _plan, path)
    ids = np.asarray(ids, np.int64).reshape(-1)
    want = np.unique(ids)
    where = np.searchsorted(plan["ids"], want)
    missing = want[(where >= len(plan["ids"])) | (plan["ids"][np.minimum(where, len(plan["ids"]) - 1)] != want)] \
        if len(plan["ids"]) else want
    err = f"{path}: no cell(s) {missing[:10].tolist()} in this checkpoint" if len(missing) else None
    _raise_any(comm, err)
    packs, err = [], None
    try:
        f = _open(path, comm)
    except CheckpointError as exc:
        f, err = None, str(exc)
    _raise_any(comm, err)
    with f:
        try:
            packs, err = _read_positions(path, f, plan, where, _collective_dxpl() if parallel_io(comm) else None)
        except Exception as exc:  # noqa: BLE001 - reported on every rank below
            err = f"{path}: unreadable ({type(exc).__name__}: {exc})"
    _raise_any(comm, err)
    by_id = {p["id"]: p for p in packs}
    out = []
    seen = set()
    for i in ids.tolist():
        p = by_id[i]
        out.append(_copy_pack(p) if i in seen else p)
        seen.add(i)
    return out


def _copy_pack(p):
    q = dict(p, sets={k: v.copy() for k, v in p["sets"].items()})
    for k in ("X", "x", "tets", "tris"):
        q[k] = p[k].copy()
    q["x_last"] = None if p["x_last"] is None else p["x_last"].copy()
    return q


def _scan(path, fn=None) -> dict:
    """Serial. Full check: header, metadata, index, every cell's CRC; calls fn(packs) on
    each chunk of cells. Returns the header."""
    def go():
        plan = _plan(path)
        h = _read_header(path)[0]
        with _open(path) as f:
            n = len(plan["ids"])
            for a in range(0, n, _CHUNK_CELLS):
                packs, err = _read_positions(path, f, plan, np.arange(a, min(n, a + _CHUNK_CELLS)), None)
                if err:
                    raise CheckpointError(err)
                if fn is not None:
                    fn(packs)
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
