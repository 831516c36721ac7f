"""Atomic writes and resumable sharded output for long jobs.

A job writes items (piles, frames, ...) as files; ``manifest.json`` lists only finished files, and every
file is written to a temporary name and renamed into place, so a crash leaves either the old or the new
state, never a partial file listed in the manifest. On restart, ``ShardedOutput.done`` tells which items
exist and the job continues from there without duplicating work.
"""

from __future__ import annotations

import io
import json
import os
import pathlib
import tempfile
from typing import Any, Mapping

import numpy as np


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same folder + fsync + rename)."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600 files
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_save_npz(path: str | os.PathLike, compress: bool = True, **arrays: np.ndarray) -> None:
    """``np.savez(_compressed)`` to ``path`` atomically."""
    buf = io.BytesIO()
    (np.savez_compressed if compress else np.savez)(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def _differing_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted keys where two JSON-like dicts differ (a key missing on one side counts), for error messages."""
    if not (isinstance(a, dict) and isinstance(b, dict)):
        return [prefix or "<root>"] if a != b else []
    out: list[str] = []
    for k in sorted(set(a) | set(b)):
        name = f"{prefix}.{k}" if prefix else str(k)
        if k not in a or k not in b:
            out.append(name + (" (missing in existing)" if k not in a else " (missing in requested)"))
        else:
            out += _differing_keys(a[k], b[k], name)
    return out


class ShardedOutput:
    """A folder of item files plus ``manifest.json`` listing finished ones.

    ``meta`` (config, object set, ...) is stored in the manifest; resuming into a folder whose
    manifest has different ``meta`` raises, so two jobs are never mixed in one folder.
    """

    def __init__(self, root: str | os.PathLike, meta: Mapping[str, Any]):
        self.root = pathlib.Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.manifest_path = self.root / "manifest.json"
        meta = json.loads(json.dumps(dict(meta)))  # normalise (tuples -> lists)
        if self.manifest_path.exists():
            m = json.loads(self.manifest_path.read_text())
            if m.get("meta") != meta:
                raise ValueError(
                    f"{self.root} holds output of another job (manifest meta differs in "
                    f"{_differing_keys(m.get('meta'), meta)}); use a new out folder.\n"
                    f"existing: {m.get('meta')}\nrequested: {meta}"
                )
            self.items: dict[str, Any] = m["items"]
        else:
            self.items = {}
        self.meta = meta
        self._flush()

    @property
    def done(self) -> set[str]:
        return set(self.items)

    def _flush(self) -> None:
        atomic_write_json(self.manifest_path, {"meta": self.meta, "items": self.items})

    def add(self, key: str, info: Any = None) -> None:
        """Record item ``key`` as finished (call after its files are written atomically)."""
        self.add_many({key: info})

    def add_many(self, items: Mapping[str, Any]) -> None:
        """Record several finished items with one manifest rewrite."""
        self.items.update(items)
        self._flush()
