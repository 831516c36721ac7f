"""Jobs split over several processes (GPUs, hosts) on JAX's distributed runtime.

A generation job is a list of shards, shard ``k`` depending only on (seed, k). Process ``p`` of ``P`` takes the
shards ``k`` with ``k % P == p`` (:func:`process_shards`), writes them into the shared output folder and records
them in its own manifest part (``sim.io.ShardedOutput(part=p)``); the parts are merged on read, so a resumed job
(with any number of processes) skips whatever any process finished, and process 0 writes the merged
``manifest.json`` once every process is done (:func:`barrier`).

Settings (config group ``distributed``, :class:`DistSettings`): ``enabled`` starts ``jax.distributed`` (the
coordinator, process count and id from the keys or, where those are unset, the standard environment variables
``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID``). ``enabled: false`` with
``num_processes > 1`` splits the job without the runtime (independent processes, e.g. a scheduler's job array):
each writes its shards and part; nothing waits for the others, and any later run merges the parts.

One process per GPU: ``python -m sim.distributed launch N [--one-gpu-each] -- python -m experiments.gen_piles ...``
starts N processes on this host with the environment variables set (coordinator 127.0.0.1 on a free port,
``distributed.enabled=true`` appended to the command); ``--one-gpu-each`` gives process ``d`` only GPU ``d``
(``CUDA_VISIBLE_DEVICES``), so each runs its own stream of worlds on its own device.

Every local device of ONE process (no runtime needed): the MJX-JAX pile batch (``sim.backends.MjxOptions.devices``,
gen_piles ``mjx_devices``; default all) and batched MJX-JAX drops (``sim.drops.drop(devices=)``) are split over the
process's devices by a ``NamedSharding`` on the world axis; MuJoCo Warp runs on one device (one process per GPU).
Training: ``experiments/train_posenet.py`` (``distributed.*``: data parallel over every device of every process,
each process loading its rows of the global batch) and ``skills.safepicking.train`` (``TrainConfig.devices``: the
learner step over this process's devices) on ``mf.learning.make_mesh``.
"""

from __future__ import annotations

import dataclasses
import os
import socket
import subprocess
import sys
from typing import Any, Sequence

ENV_COORDINATOR, ENV_NUM_PROCESSES, ENV_PROCESS_ID = "JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"


@dataclasses.dataclass(frozen=True)
class DistSettings:
    enabled: bool = False  # start jax.distributed
    coordinator: str | None = None  # host:port of process 0 (None: $JAX_COORDINATOR_ADDRESS)
    num_processes: int = 0  # processes of the job (0: $JAX_NUM_PROCESSES, else 1)
    process_id: int = -1  # this process (-1: $JAX_PROCESS_ID, else 0)
    timeout_s: float = 86400.0  # how long process 0 waits for the others at the end

    @classmethod
    def from_config(cls, group: Any) -> "DistSettings":
        """From a config group (dataclass, mapping or None) holding some of the fields."""
        if group is None:
            return cls()
        d = group.to_dict() if hasattr(group, "to_dict") else dict(group)
        return cls(**{f.name: d[f.name] for f in dataclasses.fields(cls) if f.name in d})


@dataclasses.dataclass(frozen=True)
class Topology:
    process_id: int
    num_processes: int
    runtime: bool  # jax.distributed is running (barriers possible)

    @property
    def part(self) -> int | None:
        """The manifest part this process writes (None: the only writer)."""
        return self.process_id if self.num_processes > 1 else None


def _env_int(name: str, default: int) -> int:
    v = os.environ.get(name, "")
    try:
        return int(v) if v.strip() else default
    except ValueError:
        raise ValueError(f"environment variable {name}={v!r} is not an integer; set it to a number or unset it") from None


def resolve(s: DistSettings) -> tuple[str | None, int, int]:
    """(coordinator, num_processes, process_id) from the settings, unset ones from the environment."""
    coord = s.coordinator or os.environ.get(ENV_COORDINATOR) or None
    n = s.num_processes or _env_int(ENV_NUM_PROCESSES, 1)
    p = s.process_id if s.process_id >= 0 else _env_int(ENV_PROCESS_ID, 0)
    if n < 1 or not 0 <= p < n:
        raise ValueError(f"distributed: process_id {p} must be in [0, num_processes={n}); set distributed.process_id "
                         f"and distributed.num_processes (or ${ENV_PROCESS_ID} / ${ENV_NUM_PROCESSES})")
    return coord, n, p


_STARTED: list[Topology] = []  # jax.distributed can start once per process


def initialize(s: DistSettings) -> Topology:
    """Start jax.distributed where ``s.enabled`` (once per process; call before any other JAX use) and return this
    process's place in the job."""
    coord, n, p = resolve(s)
    if not s.enabled:
        return Topology(p, n, False)
    if _STARTED:
        return _STARTED[0]
    if n > 1 and not coord:
        raise ValueError("distributed.enabled with several processes needs distributed.coordinator=HOST:PORT "
                         f"(or ${ENV_COORDINATOR}); process 0 listens there")
    import jax

    jax.distributed.initialize(coordinator_address=coord or f"127.0.0.1:{free_port()}", num_processes=n,
                               process_id=p)
    _STARTED.append(Topology(jax.process_index(), jax.process_count(), True))
    return _STARTED[0]


def process_shards(n_shards: int, topo: Topology) -> list[int]:
    """Shards ``k`` of this process: ``k % num_processes == process_id`` (round robin)."""
    return [k for k in range(n_shards) if k % topo.num_processes == topo.process_id]


def barrier(name: str, topo: Topology, timeout_s: float) -> None:
    """Wait until every process of the job reaches ``name`` (nothing without the runtime). Uses the coordinator's
    key-value service (no device collective: works on any backend, CPUs included)."""
    if not topo.runtime or topo.num_processes == 1:
        return
    from jax._src import distributed as jd  # the public API has no barrier without device collectives

    try:
        jd.global_state.client.wait_at_barrier(name, int(timeout_s * 1000))
    except Exception as e:
        raise RuntimeError(f"distributed: not every process reached {name!r} within {timeout_s:.0f} s ({e}); a "
                           "process failed or was stopped: rerun the same command to finish the missing shards") from e


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(n: int, cmd: Sequence[str], one_gpu_each: bool = False, port: int | None = None,
           env: dict | None = None) -> list[subprocess.Popen]:
    """Start ``n`` processes of ``cmd`` (+ ``distributed.enabled=true``) on this host as one job (coordinator
    127.0.0.1:``port``, a free one by default); returns them (not waited for)."""
    addr = f"127.0.0.1:{port or free_port()}"
    procs = []
    for p in range(n):
        e = {**os.environ, **(env or {}), ENV_COORDINATOR: addr, ENV_NUM_PROCESSES: str(n), ENV_PROCESS_ID: str(p)}
        if one_gpu_each:
            e["CUDA_VISIBLE_DEVICES"] = str(p)
        procs.append(subprocess.Popen(list(cmd) + ["distributed.enabled=true"], env=e))
    return procs


def _main(argv: Sequence[str]) -> int:
    usage = "usage: python -m sim.distributed launch N [--one-gpu-each] -- COMMAND ..."
    if len(argv) < 4 or argv[0] != "launch" or "--" not in argv or not argv[1].isdigit() or int(argv[1]) < 1:
        print(usage, file=sys.stderr)
        return 2
    sep = argv.index("--")
    procs = launch(int(argv[1]), argv[sep + 1:], one_gpu_each="--one-gpu-each" in argv[2:sep])
    rcs = [p.wait() for p in procs]
    return max(rcs, key=abs)


if __name__ == "__main__":
    raise SystemExit(_main(sys.argv[1:]))
