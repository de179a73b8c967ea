"""Writing a checkpoint: collective, atomic (a temporary file, flagged complete, fsynced,
renamed), with the free-space check and the rotation of old checkpoints."""
from __future__ import annotations

import json
import os
from datetime import datetime, timezone
from pathlib import Path

import h5py
import numpy as np

from hpccell.testhooks import disk_full
from hpccell.checkpoint.h5io import _collective_dxpl, _create, _exchange, _put, _split
from hpccell.checkpoint.reader import _read_header, latest
from hpccell.checkpoint.schema import _listing
from hpccell.checkpoint.schema import (CheckpointError, CheckpointWriteError, FORMAT, SCHEMA_VERSION, _BIG_TEXT,
                                       _FLOATS, _INTS, _MPI_LOR, _TMP, _encode_meta, _geometry, _index_crc,
                                       _meta_crc, _on_root, _raise_any, cell_crc, checkpoint_path, normalise_pack,
                                       parallel_io)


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
