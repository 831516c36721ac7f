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
import warnings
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


def save_cache_npz(path: str | os.PathLike, compress: bool = True, **arrays: np.ndarray) -> None:
    """Atomic cache write (``atomic_save_npz``); an unwritable cache folder only warns (the caller still
    returns its result)."""
    try:
        atomic_save_npz(path, compress=compress, **arrays)
    except OSError as e:
        warnings.warn(f"could not write cache file {path}: {e}")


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


def _read_json(path: pathlib.Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: unreadable manifest ({e}); use a new out folder") from None


def manifest_files(root: str | os.PathLike) -> list[pathlib.Path]:
    """``manifest.json`` (if any) then the per-process parts ``manifest.p{p}.json`` of a folder, in process order."""
    root = pathlib.Path(root)
    parts = sorted(root.glob("manifest.p*.json"), key=lambda q: int(q.name[len("manifest.p"):-len(".json")])
                   if q.name[len("manifest.p"):-len(".json")].isdigit() else -1)
    main = root / "manifest.json"
    return ([main] if main.exists() else []) + [q for q in parts if q.name[len("manifest.p"):-len(".json")].isdigit()]


def read_meta(root: str | os.PathLike) -> dict | None:
    """The job meta of a folder's manifest (or of a manifest part), None if there is none."""
    files = manifest_files(root)
    return _read_json(files[0]).get("meta") if files else None


class ShardedOutput:
    """A folder of item files plus ``manifest.json`` listing finished ones.

    ``meta`` (config, object set, ...) is stored in the manifest; resuming into a folder whose
    manifest has different ``meta`` raises, so two jobs are never mixed in one folder.

    Several writers (processes of one job): each passes its own ``part`` and records its items in
    ``manifest.p{part}.json`` only (atomic rewrites of a file no other process writes: no locks). Reading merges
    ``manifest.json`` and every part, so :attr:`done` lists what any process finished; :meth:`merge` (one process,
    once all writers are done) writes the merged ``manifest.json`` and removes the parts. A single writer
    (``part=None``) merges leftover parts of an earlier multi-process run when it opens the folder.
    """

    def __init__(self, root: str | os.PathLike, meta: Mapping[str, Any], path_keys: Sequence[str] = (),
                 part: int | None = None):
        """``path_keys``: top-level keys of ``meta`` holding file paths, stored resolved (absolute), so the same
        folder named by another path (relative, ``~``, a link) is the same job."""
        self.root = pathlib.Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.manifest_path = self.root / "manifest.json"
        self.part = part
        self.part_path = None if part is None else self.root / f"manifest.p{int(part)}.json"
        self.meta = json.loads(json.dumps(resolve_paths(meta, path_keys)))  # normalise (tuples -> lists)
        self.refresh()
        own = self.part_path if self.part_path is not None else self.manifest_path
        self._own: dict[str, Any] = dict(_read_json(own)["items"]) if own.exists() else {}
        if part is None:
            self.merge()
        else:
            self._flush()

    def refresh(self) -> None:
        """Re-read the manifest and every part (other writers' progress); raises if one holds another job."""
        items: dict[str, Any] = {}
        for path in manifest_files(self.root):
            m = _read_json(path)
            if m.get("meta") != self.meta:
                raise ValueError(
                    f"{self.root} holds output of another job "
                    f"({'manifest' if path == self.manifest_path else 'manifest part ' + path.name} meta differs in "
                    f"{_differing_keys(m.get('meta'), self.meta)}); use a new out folder.\n"
                    f"existing: {m.get('meta')}\nrequested: {self.meta}"
                )
            items.update(m["items"])
        self.items: dict[str, Any] = items

    @property
    def done(self) -> set[str]:
        return set(self.items)

    def _flush(self) -> None:
        if self.part_path is None:
            atomic_write_json(self.manifest_path, {"meta": self.meta, "items": self.items})
        else:
            atomic_write_json(self.part_path, {"meta": self.meta, "items": self._own})

    def add(self, key: str, info: Any = None) -> None:
        """Record item ``key`` as finished (call after its files are written atomically)."""
        self.add_many({key: info})

    def add_many(self, items: Mapping[str, Any]) -> None:
        """Record several finished items with one manifest rewrite."""
        self.items.update(items)
        self._own.update(items)
        self._flush()

    def merge(self) -> None:
        """Write ``manifest.json`` with the items of every part and remove the parts (call when no other writer
        is running: after the job's last barrier, or as the only writer)."""
        parts = [q for q in manifest_files(self.root) if q != self.manifest_path]
        self.refresh()
        atomic_write_json(self.manifest_path, {"meta": self.meta, "items": self.items})
        for q in parts:
            q.unlink(missing_ok=True)
        if self.part_path is not None:
            self._own = {}
            self.part_path = None  # the merged manifest is this writer's from now on
