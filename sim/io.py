"""Atomic writes and resumable sharded output for long jobs.

A job writes items (piles, frames, ...) as files; ``manifest.json`` lists only finished files, and every
file is written to a temporary name and renamed into place, so a crash leaves either the old or the new
state, never a partial file listed in the manifest. On restart, ``ShardedOutput.done`` tells which items
exist and the job continues from there without duplicating work.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import pathlib
import signal
import sys
import tempfile
from typing import Any, Mapping, Sequence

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


def resolve_paths(meta: Mapping[str, Any], keys: Sequence[str]) -> dict[str, Any]:
    """A copy of ``meta`` whose values at ``keys`` (paths or None) are resolved absolute path strings."""
    out = dict(meta)
    for k in keys:
        if out.get(k) not in (None, ""):
            out[k] = str(pathlib.Path(str(out[k])).expanduser().resolve())
    return out


class _LineStream:
    """File wrapper for progress bars on a non-terminal: each redraw (``\\r...``) becomes one plain line."""

    def __init__(self, stream):
        self.stream = stream

    def write(self, s: str) -> None:
        s = s.replace("\r", "").strip()
        if s:
            self.stream.write(s + "\n")

    def flush(self) -> None:
        self.stream.flush()


def progress(iterable=None, **kw):
    """A tqdm progress bar on stderr that also reports when stderr is not a terminal (a log file, a pipe):
    there it prints one plain line at most every ``mininterval`` s (default 10) instead of vanishing.
    ``disable=True`` still turns it off."""
    from tqdm import tqdm

    stream = kw.pop("file", sys.stderr)
    if not (hasattr(stream, "isatty") and stream.isatty()):
        kw.setdefault("mininterval", 10.0)
        kw.setdefault("ascii", True)
        kw["leave"] = True
        stream = _LineStream(stream)
    kw.setdefault("disable", False)
    return tqdm(iterable, file=stream, **kw)


@contextlib.contextmanager
def sigint_ignored_in_children():
    """Processes started inside this block ignore SIGINT (Ctrl-C): the ignored disposition survives their exec, so
    a spawned worker stays quiet while the parent handles the interrupt and terminates it."""
    try:
        old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


class ShardedOutput:
    """A folder of item files plus ``manifest.json`` listing finished ones.

    ``meta`` (config, object set, ...) is stored in the manifest; resuming into a folder whose
    manifest has different ``meta`` raises, so two jobs are never mixed in one folder.
    """

    def __init__(self, root: str | os.PathLike, meta: Mapping[str, Any], path_keys: Sequence[str] = ()):
        """``path_keys``: top-level keys of ``meta`` holding file paths, stored resolved (absolute), so the same
        folder named by another path (relative, ``~``, a link) is the same job."""
        self.root = pathlib.Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.manifest_path = self.root / "manifest.json"
        meta = json.loads(json.dumps(resolve_paths(meta, path_keys)))  # normalise (tuples -> lists)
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
