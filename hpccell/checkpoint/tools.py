"""Checkpoint tools: export to NumPy, the stored scene's name, the summary
``hpccell info`` prints."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from hpccell.checkpoint.reader import _read_header, _scan, _validate_serial
from hpccell.checkpoint.schema import CheckpointError, SCHEMA_VERSION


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
