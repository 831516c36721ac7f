"""One entry for every experiment script: argv -> typed config -> run -> JSON + table, with user-facing failures.

    def run(cfg: Config) -> dict: ...                        # the script's work (raises on bad input)

    def main(argv=None) -> dict:
        return harness.main("gen_piles", run, argv, resumable=True)

    if __name__ == "__main__":
        main()

:func:`main` reads ``configs/<name>.yaml`` into its schema (``configs/<name>.py``, or ``config_cls``) with the
``key=value`` arguments applied, sets up the JAX compile cache from ``compile_cache`` (and ``XLA_FLAGS`` from
``xla_flags``) where the config has those keys, and calls ``run(cfg)``. Called from the command line
(``argv=None``) it also handles:

* ``--help`` / ``-h``: every key with its default and meaning (the YAML's comments), exit 0;
* a user mistake (:class:`ConfigError`, ValueError, FileNotFoundError: bad key, bad value, missing folder):
  one paragraph ``<name>: error: ...`` on stderr, no traceback, exit 2 (any other exception keeps its traceback);
* Ctrl-C: one line on stderr (for ``resumable`` jobs: rerunning the same command resumes), exit 130.

Called with a list (tests, other scripts) it raises instead. Rendering: importing ``experiments`` sets
``MUJOCO_GL=egl`` unless it is set (:func:`setup_rendering`); on a machine without EGL (no GPU driver) it falls
back to ``osmesa`` (software, slow; needs libOSMesa); set ``MUJOCO_GL=osmesa`` (or ``glfw`` with a display)
yourself to choose. Helpers for the outputs: :func:`hardware` (the record every benchmark stores),
:func:`table` (markdown with sensibly rounded floats), :func:`write_json`, :func:`write_bench` (a benchmark's
``summary.json`` + ``table.md`` naming the hardware).
"""

from __future__ import annotations

import ctypes.util
import dataclasses
import gc
import math
import os
import platform
import sys
import textwrap
import time
from typing import Any, Callable, Mapping, Sequence

from experiments import config as cfgmod
from experiments.config import ConfigError

USER_ERRORS = (ConfigError, ValueError, FileNotFoundError)
INTERRUPTED = "interrupted"
INTERRUPTED_RESUMABLE = "interrupted; rerun the same command to resume (finished shards are kept)"


# ------------------------------------------------------------------------------------------------ set-up


def setup_rendering() -> str:
    """``MUJOCO_GL`` for MuJoCo's offscreen rendering (set before ``import mujoco``): left alone if set, else
    ``egl`` (GPU or Mesa EGL), else ``osmesa`` where no libEGL is found. Returns the value."""
    if not os.environ.get("MUJOCO_GL"):
        egl = ctypes.util.find_library("EGL") is not None
        os.environ["MUJOCO_GL"] = "egl" if egl or ctypes.util.find_library("OSMesa") is None else "osmesa"
    return os.environ["MUJOCO_GL"]


def setup_jax(cfg: Any) -> None:
    """``XLA_FLAGS`` from ``cfg.xla_flags`` (before JAX starts) and the persistent compile cache from
    ``cfg.compile_cache``, for configs that have those keys."""
    flags = getattr(cfg, "xla_flags", None)
    if flags:
        os.environ["XLA_FLAGS"] = flags
    cache = getattr(cfg, "compile_cache", None)
    if cache:
        from mf.learning import enable_compile_cache

        enable_compile_cache(cache)


# ------------------------------------------------------------------------------------------------ help


def _yaml_comments(text: str) -> tuple[list[str], list[tuple[str | None, str]]]:
    """(header lines, entries) of a config YAML, entries in file order: (dotted key, its comment) for each key (its
    trailing ``# ...`` plus the comment-only lines indented below it) and (None, text) for a comment line at
    column 0 after the header (a section note). PyYAML drops comments; this reads the layout the configs use."""
    header: list[str] = []
    entries: list[list] = []
    stack: list[tuple[int, str]] = []  # (indent, key) of the enclosing groups
    for line in text.splitlines():
        stripped = line.strip()
        indent = len(line) - len(line.lstrip())
        if not stripped:
            continue
        if stripped.startswith("#"):
            body = stripped.lstrip("#").strip()
            if not entries:
                header.append(body)
            elif indent > 0 and entries[-1][0] is not None:
                entries[-1][1] = (entries[-1][1] + " " + body).strip()
            else:
                entries.append([None, body])
            continue
        key, _, rest = stripped.partition(":")
        while stack and stack[-1][0] >= indent:
            stack.pop()
        dotted = ".".join([k for _, k in stack] + [key.strip()])
        stack.append((indent, key.strip()))
        comment = rest.split(" #", 1)[1] if " #" in rest else (rest.split("#", 1)[1] if rest.lstrip().startswith("#") else "")
        entries.append([dotted, comment.strip()])
    return header, [tuple(e) for e in entries]


def _show(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_show(x) for x in v) + "]"
    return str(v) if v != "" else '""'


def help_text(name: str, cls) -> str:
    """Usage of script ``name``: every key of ``cls`` with its default (``configs/<name>.yaml``), type and meaning."""
    raw, text = cfgmod.load_yaml(name)
    header, entries = _yaml_comments(text)
    rows: dict[str, str] = {}  # dotted key -> "key = default [type]"

    def walk(group_cls, values: Mapping[str, Any], prefix: str) -> None:
        for fname, (f, tp) in cfgmod._fields(group_cls).items():
            key, sub = prefix + fname, cfgmod._group_type(tp)
            if sub is not None:
                rows[key] = f"{key}.*  (group)"
                walk(sub, values.get(fname) or {}, key + ".")
            else:
                default = _show(values[fname]) if fname in values else f"{_show(f.default)} (dataclass default)"
                rows[key] = f"{key} = {default}  [{cfgmod._type_name(tp)}]"

    walk(cls, raw, "")
    doc = " ".join(_script_doc(name).strip().split("\n\n")[0].split())
    lines = [f"usage: python -m experiments.{name} [key=value ...]   (dotted keys set a group's members: a.b=1)", ""]
    if doc:
        lines += [textwrap.fill(doc, 110), ""]
    lines += header + ["", f"keys (default [type] meaning; defaults from configs/{name}.yaml):"]
    for key, comment in entries:
        if key is None:
            lines.append(f"  -- {comment}")
        elif key in rows:
            lines.append(f"  {rows.pop(key)}" + (f"  {comment}" if comment else ""))
    lines += [f"  {r}" for r in rows.values()]  # keys the YAML leaves to a library dataclass's default
    return "\n".join(lines) + "\n"


def _script_doc(name: str) -> str:
    """The docstring of ``experiments/<name>.py``, read without running the script (its imports are slow)."""
    import ast
    import importlib.util

    spec = importlib.util.find_spec(f"experiments.{name}")
    if spec is None or not spec.origin:
        return ""
    with open(spec.origin, encoding="utf-8") as f:
        return ast.get_docstring(ast.parse(f.read())) or ""


def early_help() -> None:
    """``python -m experiments.<name> --help``: print the help and exit before the script's module (and its heavy
    imports: JAX, MuJoCo) loads. Called when the ``experiments`` package is imported; a no-op otherwise."""
    argv = list(getattr(sys, "orig_argv", []))
    if "-m" not in argv:
        return
    i = argv.index("-m")
    mod, rest = (argv[i + 1] if i + 1 < len(argv) else ""), argv[i + 2:]
    if not mod.startswith("experiments.") or not any(a in ("-h", "--help") for a in rest):
        return
    name = mod.split(".", 1)[1]
    if name in ("config", "harness"):
        return
    try:
        text = help_text(name, cfgmod.schema(name))
    except ConfigError:
        return  # not a script with a config: let Python run (and report) it as usual
    sys.stdout.write(text)
    sys.stdout.flush()
    raise SystemExit(0)


# ------------------------------------------------------------------------------------------------ entry


def _paragraph(msg: str) -> str:
    return "\n".join(textwrap.fill(p, 110, subsequent_indent="  ") if len(p) > 110 else p for p in str(msg).splitlines())


def main(name: str, run: Callable[[Any], Any], argv: Sequence[str] | None = None, *, config_cls=None,
         resumable: bool = False) -> Any:
    """Run script ``name``: config ``configs/<name>.yaml`` (schema ``config_cls``, default ``configs/<name>.py``)
    with the ``key=value`` strings ``argv`` applied (None: ``sys.argv[1:]``, handled as a command line, see the
    module docstring), then ``run(cfg)``; returns its result."""
    cls = config_cls or cfgmod.schema(name)
    cli = argv is None
    args = list(sys.argv[1:] if cli else argv)
    if any(a in ("-h", "--help") for a in args):
        sys.stdout.write(help_text(name, cls))
        raise SystemExit(0)
    if not cli:
        cfg = cfgmod.load(cls, name, args)
        setup_jax(cfg)
        return run(cfg)
    try:
        cfg = cfgmod.load(cls, name, args)
        setup_jax(cfg)
        return run(cfg)
    except KeyboardInterrupt:
        code, msg = 130, INTERRUPTED_RESUMABLE if resumable else INTERRUPTED
    except USER_ERRORS as e:
        code, msg = 2, _paragraph(f"{name}: error: {e}") + f"\n(python -m experiments.{name} --help lists the keys)"
    # the exception's frames hold renderers / pools: release them now, while their libraries still work
    # (at interpreter exit EGL contexts are torn down in arbitrary order and print errors)
    sys.last_traceback = None
    gc.collect()
    sys.stderr.write(msg + "\n")
    sys.stderr.flush()
    raise SystemExit(code)


# ------------------------------------------------------------------------------------------------ outputs


def hardware() -> dict[str, Any]:
    """Where a result was measured: CPU model and cores, the default JAX device(s), versions of jax / mujoco /
    warp (None where not installed), XLA_FLAGS, host and UTC date."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    rec: dict[str, Any] = {"cpu": cpu, "cpu_cores": os.cpu_count(), "host": platform.node()}
    try:
        import jax

        devs = jax.devices()
        rec.update(device=f"{devs[0].platform}:{getattr(devs[0], 'device_kind', '')}", n_devices=len(devs),
                   jax=jax.__version__)
    except Exception as e:  # no working JAX: still a record of the host
        rec.update(device=f"none ({type(e).__name__})", n_devices=0, jax=None)
    for mod in ("mujoco", "warp"):
        try:
            rec[mod] = __import__(mod).__version__
        except Exception:
            rec[mod] = None
    rec["xla_flags"] = os.environ.get("XLA_FLAGS", "")
    rec["date"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    return rec


def fmt(v: Any, digits: int = 4) -> str:
    """A table cell: floats to ``digits`` significant digits (no float noise like 0.26969097400001374), large ones
    as whole numbers, None as ``-``."""
    if v is None:
        return "-"
    if isinstance(v, bool) or not isinstance(v, float):
        return str(v)
    if not math.isfinite(v):
        return str(v)
    if v == 0:
        return "0"
    if abs(v) >= 10 ** digits:
        return f"{v:.0f}"
    if abs(v) < 1e-3:
        return f"{v:.{digits - 1}e}"
    return f"{v:.{digits}g}"


def table(rows: Sequence[Mapping[str, Any]], cols: Sequence[str] | None = None, extra: bool = False) -> str:
    """Markdown table of ``rows`` (dicts) over ``cols`` (default: the keys of all rows, in order); ``extra``: a
    last column with each row's other keys as ``k=v``."""
    if cols is None:
        cols = list(dict.fromkeys(k for r in rows for k in r))
    head = list(cols) + (["extra"] if extra else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [fmt(r.get(c)) if c in r else "" for c in cols]
        if extra:
            cells.append(", ".join(f"{k}={fmt(v)}" for k, v in r.items() if k not in cols))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_json(path, obj: Any) -> None:
    """``obj`` as indented JSON at ``path``, atomically (folders created)."""
    import pathlib

    from sim.io import atomic_write_json

    pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, obj)


def write_bench(out, summary: Mapping[str, Any], text: str) -> None:
    """A benchmark's outputs in folder ``out``: ``summary.json`` (``summary``, which holds the :func:`hardware` record
    under "hardware") and ``table.md`` (a line naming that hardware, then ``text``), both atomic; ``text`` printed."""
    import pathlib

    from sim.io import atomic_write_bytes

    hw = summary["hardware"]
    write_json(pathlib.Path(out) / "summary.json", summary)
    head = f"hardware: {hw['device']} x{hw.get('n_devices', 1)}, {hw['cpu']} ({hw['cpu_cores']} cores), {hw['date']}"
    atomic_write_bytes(pathlib.Path(out) / "table.md", (head + "\n\n" + text + "\n").encode())
    print(text)


def as_dict(cfg: Any) -> dict[str, Any]:
    """Plain dict of a config dataclass (for manifests and result files)."""
    return dataclasses.asdict(cfg)
