"""The checkpoint schema: its version and names, the errors, the packs (a cell's
state) and their CRCs, the run metadata's encoding and CRC."""
from __future__ import annotations

import json
import re
import zlib
from pathlib import Path

import h5py
import numpy as np
from mpi4py import MPI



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
                         f"{sorted(_PACK_KEYS)}; extend hpccell/checkpoint/schema.py and bump SCHEMA_VERSION)")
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


def _listing(directory) -> list[tuple[int, Path]]:
    """Checkpoint files of a directory, newest (highest step) first."""
    out = []
    for p in Path(directory).iterdir() if Path(directory).is_dir() else ():
        m = _NAME.match(p.name)
        if m and p.is_file():
            out.append((int(m.group(1)), p))
    return sorted(out, reverse=True)
