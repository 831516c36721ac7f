"""Learning plumbing shared by every learner (the pose network, value networks, scorers): nothing model-specific.

* :class:`OptimConfig` / :func:`make_optimizer`: Adam with optional global-norm clipping and linear warm-up (optax).
* :class:`TrainState` (frozen pytree): step, params, optax state and ``extra`` (any pytree a learner carries along,
  e.g. target-network parameters); :func:`make_train_state` builds one on the default device.
* :class:`Checkpointer`: orbax ``CheckpointManager`` storing a model-meta dict (any JSON dict) next to the state;
  restoring a checkpoint whose meta differs from the requested one raises ValueError naming the differences. In a
  job of several processes it is local to its process (host copies of replicated states; one process saves, each
  may restore).
* :func:`export_params_bf16` / :func:`load_params_bf16`: parameters as bfloat16 parts of bounded size plus a JSON
  header (large networks); :func:`save_params_npz` / :func:`load_params_npz`: float32 ``.npz`` (small networks).
* :class:`JsonlLogger`: one JSON object per line (metrics log).
* :func:`enable_compile_cache`: JAX's persistent compilation cache ("" / None: off).
* :func:`make_mesh` / :func:`shard_batch` / :func:`constrain_batch` / :func:`replicate`: data parallelism over all
  devices of the job with ``jax.sharding`` (batch split along axis 0, parameters replicated; XLA inserts the
  gradient all-reduce); a step on N devices equals the step on one device for the same global batch.
  :func:`host_copy`: numpy copies of replicated or local arrays (metrics, checkpoints, exports of a multi-process
  job, whose arrays span devices of other processes).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import time
from typing import Any

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp

from sim import io as sio

# ----------------------------------------------------------------------------------------------------------------
# Optimizer and train state
# ----------------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    lr: float = 1e-4  # Adam learning rate
    grad_clip: float = 10.0  # global-norm clip (<= 0: off)
    warmup_steps: int = 0  # linear LR warm-up
    decay_steps: int = 0  # > 0: cosine decay to end_lr_frac * lr at this step (optax.warmup_cosine_decay_schedule)
    end_lr_frac: float = 0.01


def make_lr(opt_cfg: OptimConfig):
    """Learning rate (a float or an optax schedule of the step) of ``opt_cfg``."""
    lr = opt_cfg.lr
    if opt_cfg.decay_steps > 0:
        if opt_cfg.decay_steps <= opt_cfg.warmup_steps:
            raise ValueError(f"decay_steps ({opt_cfg.decay_steps}) must exceed warmup_steps ({opt_cfg.warmup_steps})")
        lr = optax.warmup_cosine_decay_schedule(0.0, opt_cfg.lr, opt_cfg.warmup_steps, opt_cfg.decay_steps,
                                                end_value=opt_cfg.lr * opt_cfg.end_lr_frac)
    elif opt_cfg.warmup_steps > 0:
        lr = optax.linear_schedule(0.0, opt_cfg.lr, opt_cfg.warmup_steps)
    return lr


def make_optimizer(opt_cfg: OptimConfig) -> optax.GradientTransformation:
    lr = make_lr(opt_cfg)
    parts = [optax.clip_by_global_norm(opt_cfg.grad_clip)] if opt_cfg.grad_clip > 0 else []
    return optax.chain(*parts, optax.adam(lr))


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # () int32
    params: Any
    opt_state: Any
    extra: Any = None  # learner-specific pytree (e.g. target parameters); None: nothing


def make_train_state(params, optimizer: optax.GradientTransformation, extra=None) -> TrainState:
    """Step 0 state of ``params`` with a fresh ``optimizer`` state, committed to this process's first device (jit
    outputs and orbax restores are committed; a jitted step called with uncommitted arrays would compile a second
    time)."""
    state = TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=optimizer.init(params), extra=extra)
    return jax.device_put(state, jax.local_devices()[0])


# ----------------------------------------------------------------------------------------------------------------
# Checkpoints and parameter files
# ----------------------------------------------------------------------------------------------------------------


def check_meta(found: dict, want: dict, where: str, identity_key: str = "variant") -> None:
    """ValueError unless ``found`` agrees with ``want`` on every key of ``want`` (JSON-normalised; keys only in
    ``found`` are ignored); a differing ``identity_key`` (if in ``want``) is reported alone."""
    found = json.loads(json.dumps(found))
    want = json.loads(json.dumps(want))
    if identity_key in want and found.get(identity_key) != want[identity_key]:
        raise ValueError(f"{where} holds a {found.get(identity_key)!r} network but a {want[identity_key]!r} network "
                         "was requested")
    diff = {k: (found.get(k), v) for k, v in want.items() if found.get(k) != v}
    if diff:
        raise ValueError(f"{where} holds a network with another config: " +
                         ", ".join(f"{k}: found {a!r}, requested {b!r}" for k, (a, b) in diff.items()))


class Checkpointer:
    """Orbax checkpoints of a :class:`TrainState` (or any pytree with a ``step``) in ``directory``, with ``meta``
    (a JSON dict describing the model: config, class set, ...) stored next to each step.

    ``save(state, extra)`` writes asynchronously (call ``wait()`` / ``close()`` before exiting);
    ``restore(template_state)`` returns ``(state, extra)`` of the latest step or ``None`` when there is none, and
    raises ValueError when the directory holds a checkpoint with other meta (another model).

    With ``jax.process_count() > 1`` (``jax.distributed``) the manager is this process's alone (orbax
    ``MultiprocessingOptions`` with only it active, no cross-process barrier): ``save`` stores :func:`host_copy` of a
    replicated state and must be called by one process only (the trainers: process 0); ``restore`` returns host
    values on this process's default device, to be replicated onto the job's mesh by the caller. The folder must be
    shared by the processes (the job's output folder).
    """

    def __init__(self, directory: str | os.PathLike, meta: dict, max_to_keep: int = 2,
                 identity_key: str = "variant"):
        if not isinstance(meta, dict):
            raise TypeError(f"Checkpointer meta must be a dict, got {type(meta).__name__}")
        self.directory = pathlib.Path(directory).resolve()
        self.meta = json.loads(json.dumps(meta))
        self.identity_key = identity_key
        self.local = jax.process_count() > 1
        mp = {}
        if self.local:
            p = jax.process_index()
            mp["multiprocessing_options"] = ocp.options.MultiprocessingOptions(
                primary_host=p, active_processes={p}, barrier_sync_key_prefix=f"process{p}")
        self.manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True, **mp)
        )

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, state, extra: dict | None = None, force: bool = True) -> None:
        if self.local:
            state = host_copy(state)
        step = int(jax.device_get(state.step))
        meta = {"model": self.meta, "step": step, "extra": extra or {}}
        self.manager.save(
            step,
            args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
            force=force,
        )

    def restore(self, template) -> tuple[Any, dict] | None:
        step = self.manager.latest_step()
        if step is None:
            return None
        meta = self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        check_meta(meta["model"], self.meta, f"checkpoint {self.directory}/{step}", self.identity_key)
        if self.local:  # host values on this process's device (the template may span other processes' devices)
            template = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), template)
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, template)
        restored = self.manager.restore(
            step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract))
        )["state"]
        return restored, meta.get("extra", {})

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()


def _leaf_name(path) -> str:
    return "/".join(str(getattr(p, "key", p)) for p in path)


def flatten_params(params) -> dict[str, np.ndarray]:
    """{"a/b/c": host array} of a parameter pytree (names from the pytree paths)."""
    return {_leaf_name(path): np.asarray(jax.device_get(leaf))
            for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]}


def _unflatten(flat: dict[str, np.ndarray], template, where: str, convert):
    def leaf(path, t):
        name = _leaf_name(path)
        if name not in flat:
            raise ValueError(f"{where}: parameter {name} missing")
        a = flat[name]
        if tuple(a.shape) != tuple(t.shape):
            raise ValueError(f"{where}: parameter {name} has shape {a.shape}, expected {t.shape}")
        return convert(a)

    return jax.tree_util.tree_map_with_path(leaf, template)


def export_params_bf16(params, out_dir: str | os.PathLike, meta: dict, prefix: str = "params",
                       max_part_mib: float = 15.0, extra: dict | None = None) -> list[pathlib.Path]:
    """Write params as bfloat16 into ``{prefix}_{i:02d}.bin`` parts of at most ``max_part_mib`` MiB each (one flat
    byte stream split anywhere, so single large kernels are fine), plus ``{prefix}.json`` (``meta`` as "model", leaf
    names/shapes/offsets, part list, ``extra``). Returns the written paths."""
    out_dir = pathlib.Path(out_dir)
    leaves, chunks, offset = [], [], 0
    for name, a in flatten_params(params).items():
        b = np.ascontiguousarray(np.asarray(jnp.asarray(a, jnp.bfloat16)).view(np.uint16))
        leaves.append({"name": name, "shape": list(a.shape), "offset": offset, "size": int(b.size)})
        chunks.append(b.ravel())
        offset += b.size
    data = np.concatenate(chunks).tobytes() if chunks else b""
    limit = max(2, int(max_part_mib * 2**20) // 2 * 2)
    paths = []
    for i in range(max(1, -(-len(data) // limit))):
        p = out_dir / f"{prefix}_{i:02d}.bin"
        sio.atomic_write_bytes(p, data[i * limit : (i + 1) * limit])
        paths.append(p)
    header = {"model": meta, "dtype": "bfloat16", "parts": [p.name for p in paths], "leaves": leaves,
              "n_params": int(offset), "extra": extra or {}}
    sio.atomic_write_json(out_dir / f"{prefix}.json", header)
    return paths + [out_dir / f"{prefix}.json"]


def load_params_bf16(directory: str | os.PathLike, template, meta: dict | None = None, prefix: str = "params",
                     identity_key: str = "variant"):
    """Parameters written by :func:`export_params_bf16` as float32, shaped like ``template`` (a pytree of arrays or
    ``jax.ShapeDtypeStruct``). ValueError if the header's meta differs from ``meta`` (None: not checked), or files
    are missing / truncated / of other shapes."""
    directory = pathlib.Path(directory)
    meta_path = directory / f"{prefix}.json"
    if not meta_path.exists():
        raise ValueError(f"no exported parameters at {meta_path}")
    header = json.loads(meta_path.read_text())
    if meta is not None:
        check_meta(header["model"], meta, str(meta_path), identity_key)
    missing = [n for n in header["parts"] if not (directory / n).exists()]
    if missing:
        raise ValueError(f"{meta_path}: parameter part files missing: {missing}")
    data = np.frombuffer(b"".join((directory / n).read_bytes() for n in header["parts"]), np.uint16)
    if data.size != header["n_params"]:
        raise ValueError(f"{meta_path}: parts hold {data.size} values, expected {header['n_params']} (truncated?)")
    flat = {l["name"]: data[l["offset"] : l["offset"] + l["size"]].reshape(l["shape"]) for l in header["leaves"]}
    return _unflatten(flat, template, str(meta_path), lambda a: jnp.asarray(a.view(jnp.bfloat16).astype(np.float32)))


def save_params_npz(path: str | os.PathLike, params, meta: dict) -> None:
    """Small parameter pytrees as one float32 ``.npz`` (atomic) with ``meta`` (JSON dict) stored inside."""
    flat = {f"p:{k}": v for k, v in flatten_params(params).items()}
    sio.atomic_save_npz(path, compress=False, _meta=np.frombuffer(json.dumps(meta, sort_keys=True).encode(), np.uint8),
                        **flat)


def load_params_npz(path: str | os.PathLike, template, meta: dict | None = None, identity_key: str = "variant"):
    """Parameters of :func:`save_params_npz` shaped like ``template``; ValueError on other meta (None: unchecked),
    a missing file, leaf or shape."""
    path = pathlib.Path(path)
    if not path.exists():
        raise ValueError(f"no parameter file at {path}")
    with np.load(path) as z:
        found = json.loads(bytes(z["_meta"]).decode())
        flat = {k[2:]: z[k] for k in z.files if k.startswith("p:")}
    if meta is not None:
        check_meta(found, meta, str(path), identity_key)
    return _unflatten(flat, template, str(path), jnp.asarray)


# ----------------------------------------------------------------------------------------------------------------
# Metrics log, compilation cache
# ----------------------------------------------------------------------------------------------------------------


def read_jsonl(path: str | os.PathLike, upto: int | None = None, key: str = "step") -> list[dict]:
    """Records of a JSONL metrics file (:class:`JsonlLogger`); a missing file gives []. With ``upto``, the records
    whose ``key`` is past ``upto`` are also removed from the file (atomically; records without ``key`` are kept): a
    run cut off after its last checkpoint logged steps that its resumed run repeats."""
    from sim import io as sio

    path = pathlib.Path(path)
    if not path.exists():
        return []
    recs = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    keep = [r for r in recs if upto is None or r.get(key) is None or r[key] <= upto]
    if len(keep) != len(recs):
        sio.atomic_write_bytes(path, "".join(json.dumps(r) + "\n" for r in keep).encode())
    return keep


class JsonlLogger:
    """Append one JSON object per line (metrics per step, scalars converted to float, ``time`` added unless given);
    flushed every ``flush_every`` lines. Usable as a context manager."""

    def __init__(self, path: str | os.PathLike, flush_every: int = 1):
        self.path = pathlib.Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.f = open(self.path, "a")
        self.flush_every, self.n = flush_every, 0

    def log(self, **record) -> None:
        rec = {k: (float(v) if isinstance(v, (np.floating, np.integer, jax.Array, np.ndarray)) and np.ndim(v) == 0
                   else v) for k, v in record.items()}
        rec.setdefault("time", time.time())
        self.f.write(json.dumps(rec) + "\n")
        self.n += 1
        if self.n % self.flush_every == 0:
            self.f.flush()

    def close(self) -> None:
        self.f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def enable_compile_cache(path: str | os.PathLike | None) -> None:
    """Turn on JAX's persistent compilation cache in ``path`` (None or "": leave it off): programs that took at least
    1 s to compile are kept, whatever their size, so a later process with the same shapes skips compiling them."""
    if path:
        pathlib.Path(path).mkdir(parents=True, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", str(path))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


# ----------------------------------------------------------------------------------------------------------------
# Multi-device data parallelism
# ----------------------------------------------------------------------------------------------------------------


def make_mesh(devices=None) -> jax.sharding.Mesh:
    """1-D ``data`` mesh over all devices of the job (every local device with one process; with
    ``jax.distributed`` running, every device of every process), or over ``devices``."""
    devices = list(jax.devices() if devices is None else devices)
    return jax.sharding.Mesh(np.asarray(devices), ("data",))


def data_sharding(mesh: jax.sharding.Mesh) -> jax.sharding.NamedSharding:
    """Sharding of a batch on ``mesh``: axis 0 split over the ``data`` axis."""
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))


def _check_divisible(n_rows: int, n: int) -> None:
    if n_rows % n:
        raise ValueError(f"batch size {n_rows} is not divisible by the {n} devices of the mesh; choose a batch size "
                         f"that is a multiple of {n}")


def shard_batch(batch, mesh: jax.sharding.Mesh):
    """Put a batch (any pytree with leading batch axis) on the mesh, split along axis 0. With several processes
    each passes its own rows (the global batch is their concatenation in process order)."""
    sharding = data_sharding(mesh)
    n_proc = len({d.process_index for d in mesh.devices.flat})

    def put(x):
        if n_proc > 1:
            _check_divisible(x.shape[0] * n_proc, mesh.devices.size)
            return jax.make_array_from_process_local_data(sharding, np.asarray(x))
        _check_divisible(x.shape[0], mesh.devices.size)
        return jax.device_put(x, sharding)

    return jax.tree_util.tree_map(put, batch)


def constrain_batch(batch, mesh: jax.sharding.Mesh | None):
    """Inside jit: mark a batch made on the devices (e.g. sampled from a replicated replay buffer) as split along
    axis 0 over ``mesh`` (None: unchanged), so each device computes its rows' loss and gradients and XLA
    all-reduces the gradients of the replicated parameters."""
    if mesh is None:
        return batch
    sharding = data_sharding(mesh)

    def put(x):
        _check_divisible(x.shape[0], mesh.devices.size)
        return jax.lax.with_sharding_constraint(x, sharding)

    return jax.tree_util.tree_map(put, batch)


def replicate(tree, mesh: jax.sharding.Mesh):
    """Replicate a pytree (train state, model points) on every device of the mesh. A mesh over several processes
    takes this process's values from the host (every process passes the same; devices of one process cannot copy
    to another's)."""
    if len({d.process_index for d in mesh.devices.flat}) > 1:
        tree = host_copy(tree)
    return jax.device_put(tree, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))


def host_copy(tree):
    """numpy copies of a pytree's arrays: fully addressable ones whole, replicated ones spanning other processes'
    devices from this process's replica (ValueError for an array split across processes)."""

    def get(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            if not x.sharding.is_fully_replicated:
                raise ValueError(f"host_copy: an array of shape {x.shape} is split across processes; gather it first "
                                 "(jax.experimental.multihost_utils.process_allgather)")
            return np.asarray(x.addressable_data(0))
        return np.asarray(jax.device_get(x))

    return jax.tree_util.tree_map(get, tree)


def lecun_normal_host(rng: np.random.Generator, shape, fan_in: int, dtype=jnp.float32) -> jax.Array:
    """flax's default kernel init (variance scaling 1 / fan_in, normal truncated at 2 std, std corrected for the
    truncation) drawn on the host with numpy: jitting flax's own init of a network takes minutes on a small CPU,
    this takes milliseconds. ``rng`` advances (draw order = call order)."""
    std = np.sqrt(1.0 / fan_in) / 0.87962566103423978  # std of a unit normal truncated at +-2
    x = rng.standard_normal(shape)
    while (bad := np.abs(x) > 2.0).any():
        x[bad] = rng.standard_normal(int(bad.sum()))
    return jnp.asarray(std * x, dtype)


def count_params(params) -> int:
    """Number of scalars in a parameter pytree."""
    return int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(params)))


def init_params_on_host(shapes, key: jax.Array, kernel=None):
    """Parameter values for ``shapes`` (a pytree of ``jax.ShapeDtypeStruct``, e.g. ``jax.eval_shape`` of a flax
    init) with flax's default distributions, drawn on the host from a numpy generator seeded by ``key``: kernels
    :func:`lecun_normal_host` with fan_in = all axes but the last, biases 0, norm scales 1; any other leaf name
    raises. ``kernel(rng, names, shape, dtype)`` may return a kernel of its own (or None for the default); ``names``
    is the leaf's path. Leaves are drawn in the pytree's order, so a key gives the same parameters every time."""
    rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel().astype(np.uint32).tolist())

    def leaf(path, x):
        names = [str(getattr(p, "key", p)) for p in path]
        shape, name = tuple(x.shape), names[-1]
        if name == "kernel":
            own = kernel(rng, names, shape, x.dtype) if kernel is not None else None
            return own if own is not None else lecun_normal_host(rng, shape, int(np.prod(shape[:-1])), x.dtype)
        if name == "scale":
            return jnp.ones(shape, x.dtype)
        if name == "bias":
            return jnp.zeros(shape, x.dtype)
        raise ValueError(f"init_params: unexpected parameter {'/'.join(names)}")

    return jax.tree_util.tree_map_with_path(leaf, shapes)
