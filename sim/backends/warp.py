"""MuJoCo Warp through MJX (``impl="warp"``): the Warp backend and the helpers its callers share.

Warp keeps per-world Data fields (state, kinematics) and batch-global ones (the ``naconmax`` contact rows shared by
all worlds, counters, index tables). MJX's DataWarp vmaps itself: its ``DATA_NON_VMAP`` fields stay unbatched, so
only the per-world fields get the batch axis (:func:`batch_data`), and only those may be selected per world.
Its buffers are fixed (:class:`sim.backends.options.WarpOptions`): a world that overflows them raises
(:func:`check_buffer_overflows`) instead of running on without contacts. Warp is fast only in large batches.
"""

from __future__ import annotations

import contextlib

import mujoco

from sim.backends import warp_available
from sim.backends.mjx_jax import MjxSim
from sim.backends.options import WarpOptions


def require_warp(what: str) -> None:
    """RuntimeError naming the package if warp-lang is missing; ``what`` names the option that needs it."""
    if not warp_available():
        raise RuntimeError(f"{what} needs the warp-lang package (pip install 'clutterbot[warp]', i.e. warp-lang==1.19.0)")


def batch_data(d0, batch: int):
    """(Data with a leading (batch,) axis on its per-world leaves, same-structure tree of bools: per-world leaf)."""
    import jax
    import jax.numpy as jnp
    from mujoco.mjx.warp import types as wtypes

    per_world = jax.tree_util.tree_map_with_path(
        lambda path, x: getattr(path[-1], "name", None) not in wtypes.DATA_NON_VMAP, d0)
    d = jax.tree.map(lambda x, w: jnp.broadcast_to(x, (batch,) + x.shape) if w else x, d0, per_world)
    return d, per_world


def leave_gpu_memory_for_warp() -> None:
    """Make JAX allocate GPU memory on demand instead of taking 75 % of it at start.

    MuJoCo Warp allocates its own GPU buffers beside JAX's; with JAX's default preallocation large batches fail with
    "Failed to allocate ... on device 'cuda:0'" (experiments/README.md). Only takes effect if it runs
    before JAX's first device use; an explicit ``XLA_PYTHON_CLIENT_PREALLOCATE`` / ``_MEM_FRACTION`` is kept."""
    import os

    if "XLA_PYTHON_CLIENT_MEM_FRACTION" not in os.environ:
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")


def out_of_memory(e: BaseException, what: str) -> BaseException:
    """A MemoryError naming the fix for a GPU allocation failure inside a Warp call; ``e`` unchanged otherwise."""
    import os

    if "Failed to allocate" not in str(e):
        return e
    fix = "Use a smaller batch or smaller contact buffers (warp_contacts)"
    if os.environ.get("XLA_PYTHON_CLIENT_PREALLOCATE", "").lower() != "false":
        fix += (", and start the process with XLA_PYTHON_CLIENT_PREALLOCATE=false (JAX otherwise takes 75 % of the GPU "
                "before Warp allocates; the experiments scripts set it when they use Warp)")
    else:  # measured: 8192 eight-object piles failed this way with ~8 GB of the 80 GB in use, 7168 ran
        fix += " (Warp's batch limit is not the GPU's memory: 7168 eight-object piles ran on an 80 GB H100, 8192 did not)"
    return MemoryError(f"{what}: MuJoCo Warp ran out of GPU memory ({str(e).splitlines()[0][:200]}). {fix}")


def quiet_solver_limits(mx):
    """MJX Warp model ``mx`` without Warp's per-world prints when the solver or line search reaches its iteration
    limit (a normal event, silent in native MuJoCo; tens of thousands of lines per pile job). Buffer overflows still
    print, and every overflow is still recorded in ``Data.overflow`` (:func:`check_buffer_overflows`)."""
    from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType

    quiet = int(mx.opt._impl.warn_overflow) & ~int(OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS)
    return mx.tree_replace({"opt._impl.warn_overflow": quiet})  # static field: part of the treedef


def check_buffer_overflows(overflow, what: str, fix: str) -> None:
    """Raise RuntimeError if MuJoCo Warp overflowed a buffer in any world of ``overflow`` (B,) int, the per-world
    bits of MJX Warp Data (``d._impl.overflow``); ``what`` names the worlds (e.g. "piles"), ``fix`` the setting to
    raise.

    Warp drops the contacts or constraint rows that do not fit its fixed buffers (``naconmax`` contacts shared by the
    batch, ``njmax`` rows per world) and sets a sticky per-world bit; those worlds computed wrong physics. Solver
    iteration limits are not buffer overflows and are left out."""
    import numpy as np
    from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType

    bits = {"contacts (naconmax)": OverflowType.BROADPHASE | OverflowType.NARROWPHASE,
            "CCD contacts (naccdmax)": OverflowType.CCD, "constraint rows (njmax)": OverflowType.NEFC}
    ov = np.asarray(overflow).astype(np.int64).reshape(-1)
    hit = [(name, (ov & int(b)) != 0) for name, b in bits.items()]
    hit = [(name, m) for name, m in hit if m.any()]
    if hit:
        n = int(np.logical_or.reduce([m for _, m in hit]).sum())
        raise RuntimeError(f"MuJoCo Warp overflowed its {' and '.join(name for name, _ in hit)} buffers in {n} of "
                           f"{len(ov)} {what}: it dropped contacts, so those {what} are wrong. Raise {fix}")


@contextlib.contextmanager
def warp_memory_errors(what: str):
    """Re-raise a GPU allocation failure inside the block as the MemoryError of :func:`out_of_memory`; other errors
    pass unchanged. ``what`` names the batch (e.g. "4096 piles")."""
    try:
        yield
    except Exception as e:  # noqa: BLE001 - re-raised
        err = out_of_memory(e, what)
        if err is e:
            raise
        raise err from e


def put_warp_model(model: mujoco.MjModel, graph_mode: str = "default"):
    """MJX model of ``model`` with impl="warp" (``graph_mode``: one of ``WARP_GRAPH_MODES``), solver-limit prints off
    (:func:`quiet_solver_limits`)."""
    from mujoco import mjx

    gm = None
    if graph_mode != "default":
        from mujoco.mjx.warp import types as wtypes

        gm = getattr(wtypes.GraphMode, graph_mode.upper())
    return quiet_solver_limits(mjx.put_model(model, impl="warp", graph_mode=gm))


def make_warp_data(model: mujoco.MjModel, batch: int, contacts: int, rows_per_contact: int):
    """(batched Warp Data of ``batch`` worlds, tree of bools: per-world leaf): ``contacts`` contacts per world in the
    shared buffer (naconmax = batch x contacts) and ``rows_per_contact`` x contacts constraint rows per world."""
    from mujoco import mjx

    d0 = mjx.make_data(model, impl="warp", naconmax=batch * contacts, njmax=rows_per_contact * contacts)
    return batch_data(d0, batch)


def n_free_bodies(model: mujoco.MjModel) -> int:
    """Free joints of ``model`` (the objects that the default contact buffer is sized by)."""
    return int((model.jnt_type == mujoco.mjtJoint.mjJNT_FREE).sum())


class WarpSim(MjxSim):
    """:class:`sim.backends.Sim` on MuJoCo Warp through MJX: the chunk program of :class:`MjxSim` on Warp's model and
    Data. ``contacts``: contacts per world of its buffer (``WarpOptions.contacts_per_world``)."""

    impl = "warp"

    def __init__(self, model: mujoco.MjModel, batch: int, options: WarpOptions = WarpOptions()):
        require_warp("the warp backend (mjx_collision=warp / impl=warp)")
        self.contacts = options.contacts_per_world(n_free_bodies(model))
        super().__init__(model, batch, options)

    def _devices(self) -> list:
        """One device: Warp's batch-global buffers (shared contact rows, counters) cannot be split by XLA; several
        GPUs run one process each (``python -m sim.distributed launch N --one-gpu-each``)."""
        return self.jax.local_devices()[:1]

    def _variant(self) -> tuple:
        o = self.options
        return ("warp", self.batch * self.contacts, o.rows_per_contact, o.graph_mode, self.donate)

    def _put_model(self, model):
        return put_warp_model(model, self.options.graph_mode), None

    def _make_data(self, model):
        return make_warp_data(model, self.batch, self.contacts, self.options.rows_per_contact)

    def _tracing(self):
        return contextlib.nullcontext()

    def _warm_up(self, compiled) -> None:
        """Warp builds (or loads from its disk cache) its kernels on the first run: part of compiling, not of the
        first timed chunk."""
        jax, jnp = self.jax, self.jnp
        with warp_memory_errors(f"{self.batch} worlds"):
            d_copy = jax.tree.map(jnp.copy, self.d) if self.donate else self.d  # a donated state is consumed
            jax.block_until_ready(compiled(self.mx, d_copy, jnp.zeros(self.batch, bool)).qpos)

    def _errors(self):
        return warp_memory_errors(f"{self.batch} worlds")

    def _sync(self) -> None:
        self.jax.block_until_ready(self.d.qpos)  # Warp's allocation failures surface here, with the fix

    def _check(self) -> None:
        check_buffer_overflows(self.d._impl.overflow, "worlds", f"the Warp contact buffer (now {self.contacts} "
                               "contacts per world; config key warp_contacts of gen_piles / bench_piles)")
