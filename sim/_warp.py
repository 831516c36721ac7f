"""MuJoCo Warp through MJX (``impl="warp"``): what the pile (sim/piles.py) and drop (sim/drops.py) simulators share.

Warp keeps per-world Data fields (state, kinematics) and batch-global ones (the ``naconmax`` contact rows shared by
all worlds, counters, index tables). MJX's DataWarp vmaps itself: its ``DATA_NON_VMAP`` fields stay unbatched, so
only the per-world fields get the batch axis, and only those may be selected per world (``jnp.where``).
"""

from __future__ import annotations

import contextlib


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


def warp_available() -> bool:
    """True when warp-lang imports (MJX's ``impl="warp"`` can run)."""
    try:
        import warp  # noqa: F401
    except ImportError:
        return False
    return True


def leave_gpu_memory_for_warp() -> None:
    """Make JAX allocate GPU memory on demand instead of taking 75 % of it at start.

    MuJoCo Warp allocates its own GPU buffers beside JAX's; with JAX's default preallocation 4096 eight-object piles
    failed with "Failed to allocate ... on device 'cuda:0'" on an 80 GB H100 (2048 ran). Only takes effect if it runs
    before JAX's first device use; an explicit ``XLA_PYTHON_CLIENT_PREALLOCATE`` / ``_MEM_FRACTION`` is kept."""
    import os

    if "XLA_PYTHON_CLIENT_MEM_FRACTION" not in os.environ:
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")


def out_of_memory(e: BaseException, what: str) -> BaseException:
    """A MemoryError naming the fix for a GPU allocation failure inside a Warp call; ``e`` unchanged otherwise."""
    if "Failed to allocate" not in str(e):
        return e
    return MemoryError(f"{what}: MuJoCo Warp ran out of GPU memory ({str(e).splitlines()[0][:200]}). Use a smaller "
                       "batch, or start the process with XLA_PYTHON_CLIENT_PREALLOCATE=false (JAX otherwise takes 75 % "
                       "of the GPU before Warp allocates; the experiments scripts set it when they use Warp)")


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
