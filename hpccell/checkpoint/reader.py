"""Reading checkpoints: the header, metadata and index checks, any rank's share of the
cells, validation, the newest valid checkpoint of a folder."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import h5py
import numpy as np

from hpccell.checkpoint.h5io import _collective_dxpl, _exchange, _get, _split
from hpccell.checkpoint.schema import _listing
from hpccell.checkpoint.schema import (CheckpointError, FORMAT, SCHEMA_VERSION, _CHUNK_CELLS, _FLOATS, _INTS,
                                       _decode_value, _index_crc, _meta_crc, _on_root, _raise_any, cell_crc,
                                       parallel_io)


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
