"""Simulation backends behind one interface: a batch of independent MuJoCo worlds of one model.

One public entry per stage, dispatch at the top, each implementation in its own module (MJX ``_src`` style):

* :func:`resolve` (backend name, MJX implementation) -> :class:`Resolved`: the implementation to run, "auto" picking
  the faster one measured for the workload (``gpu_faster``); errors are one-paragraph messages naming the fix.
* :func:`make` (MjModel, batch, implementation, options) -> :class:`Sim`: the batch simulator.

Implementations (:class:`Impl`):

* ``native`` (:mod:`sim.backends.native`): MuJoCo's C engine through ``mujoco.rollout`` on all CPU cores; only the
  active worlds are stepped.
* ``jax`` (:mod:`sim.backends.mjx_jax`): MJX-JAX, ``jit(vmap(lax.scan(mjx.step)))`` over the whole batch; inactive
  worlds are frozen with ``where`` (fixed shapes), so a world's result does not depend on its batch mates. Collision
  by default through :mod:`sim.backends.grouped_collision`. The worlds are split over the process's local devices
  (``MjxOptions.devices``; all by default).
* ``warp`` (:mod:`sim.backends.warp`): MuJoCo Warp through MJX (``impl="warp"``: MuJoCo's own algorithms with a
  dynamic broadphase, fixed contact buffers; needs warp-lang, runs on a CPU too), same chunk program as ``jax``.

Backend-only knobs live in :mod:`sim.backends.options`. Workloads (``sim.piles``, ``sim.drops``, environments) are
written against :class:`Sim`; drops keep their own fused settle loops and use the step-building primitives of the
MJX modules (``select_rows``, ``put_warp_model``, ``make_warp_data``).
"""

from __future__ import annotations

import enum
from typing import NamedTuple, Protocol, Sequence, runtime_checkable

import numpy as np

from sim.backends.options import (MJX_COLLISIONS, PAD_MODES, WARP_CONTACTS_PER_OBJECT, WARP_GRAPH_MODES, MjxOptions,
                                  NativeOptions, Options, WarpOptions)

__all__ = ["Impl", "Sim", "Resolved", "resolve", "make", "require_jax", "warp_available", "BACKENDS", "MJX_IMPLS",
           "Options", "NativeOptions", "MjxOptions", "WarpOptions", "MJX_COLLISIONS", "PAD_MODES", "WARP_GRAPH_MODES",
           "WARP_CONTACTS_PER_OBJECT"]

BACKENDS = ("auto", "mujoco", "mjx")  # names the CLIs take (backend=)
MJX_IMPLS = ("auto", "jax", "warp")  # MJX implementations under backend="mjx"


class Impl(str, enum.Enum):
    """A simulation implementation (the value is its name in options and records)."""

    NATIVE = "native"
    JAX = "jax"
    WARP = "warp"


@runtime_checkable
class Sim(Protocol):
    """A batch of ``batch`` worlds of one model, stepped together.

    State per world: qpos (nq,), qvel (nv,), mocap_pos (nmocap, 3) (metres; mocap bodies are kinematic and move only
    through :meth:`set_state`). ``raw_steps``: world-steps computed so far (MJX counts frozen worlds too)."""

    batch: int
    raw_steps: int

    def set_state(self, rows: np.ndarray, qpos: np.ndarray, qvel: np.ndarray, mocap_pos: np.ndarray) -> None:
        """Restart worlds ``rows`` (n,) at qpos (n, nq), qvel (n, nv), mocap_pos (n, nmocap, 3), time 0."""

    def advance(self, nsteps: int, active: np.ndarray) -> None:
        """Step the worlds where ``active`` (batch,) bool is set by ``nsteps`` steps; the others keep their state."""

    def get(self) -> tuple[np.ndarray, np.ndarray]:
        """(qpos (batch, nq), qvel (batch, nv)) float64 host copies."""

    def compile(self, nsteps: int) -> None:
        """Build the program for ``nsteps``-step chunks now (MJX: trace + compile; native: nothing)."""

    def stats(self) -> dict:
        """Cost record: raw_steps, compile_s, trace_s (+ implementation extras, e.g. the collision plan)."""

    def close(self) -> None:
        """Release threads / buffers."""


def warp_available() -> bool:
    """True when warp-lang imports (MJX's ``impl="warp"`` can run)."""
    try:
        import warp  # noqa: F401
    except ImportError:
        return False
    return True


def require_jax():
    """(jax, mujoco.mjx) modules, or a RuntimeError naming the missing install."""
    try:
        import jax
        from mujoco import mjx

        jax.devices()
    except Exception as e:  # ImportError, RuntimeError from a broken jaxlib, ...
        raise RuntimeError(f"the MJX backends need a working JAX and mujoco-mjx install ({type(e).__name__}: {e}); "
                           "install them or run with backend=mujoco (native MuJoCo)") from e
    return jax, mjx


class Resolved(NamedTuple):
    """The implementation to run, why, and JAX's platform ("cpu", "gpu"; "host" for native when JAX was not asked)."""

    impl: Impl
    reason: str
    platform: str

    @property
    def backend(self) -> str:
        """The CLI name: "mujoco" (native) or "mjx"."""
        return "mujoco" if self.impl is Impl.NATIVE else "mjx"


def resolve(backend: str = "auto", impl: str = "auto", *, gpu_faster: Sequence[str] = (Impl.WARP,),
            mjx_ready: bool = True) -> Resolved:
    """The implementation to run for ``backend`` ("auto" | "mujoco" | "mjx") and MJX ``impl`` ("auto" | "jax" | "warp").

    ``gpu_faster``: the MJX implementations measured faster than native MuJoCo on a GPU for the caller's workload, in
    order of preference (piles: warp only, experiments/README.md; drops: jax, then warp). ``mjx_ready=False``: the
    caller has no MJX model (e.g. a native-only drop scene), so "auto" is native.

    * "mujoco": native. "mjx": MJX with ``impl``, "auto" there meaning the first of ``gpu_faster`` + ("jax",) that can
      run (warp needs warp-lang); raises RuntimeError if JAX does not work.
    * "auto": MJX with the first runnable implementation of ``gpu_faster`` allowed by ``impl``, when JAX has a GPU;
      else native (on a CPU native MuJoCo is hundreds of times faster than MJX)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend={backend!r} is not a simulation backend. Valid: auto (the measured faster one on "
                         "this machine), mujoco (native MuJoCo on all CPU cores), mjx (MuJoCo MJX under JAX, for a GPU). "
                         "Fix the backend= setting.")
    if impl not in MJX_IMPLS:
        raise ValueError(f"MJX implementation {impl!r} unknown. Valid: auto (warp if warp-lang imports, else jax), jax "
                         "(MJX-JAX), warp (MuJoCo Warp through MJX, needs warp-lang). Fix the setting that names it "
                         "(e.g. mjx_collision= of the pile scripts, drop.impl= of bench_drops).")
    faster = [Impl(i) for i in gpu_faster]
    runnable = lambda i: i is not Impl.WARP or warp_available()  # noqa: E731
    if backend == "mujoco":
        return Resolved(Impl.NATIVE, "requested", "host")
    if backend == "mjx":
        jax, _ = require_jax()
        if impl != "auto":
            return Resolved(Impl(impl), "requested", jax.default_backend())
        pick = next((i for i in faster + [Impl.JAX] if runnable(i)), Impl.JAX)
        return Resolved(pick, "requested (implementation: auto)", jax.default_backend())
    if not mjx_ready:
        return Resolved(Impl.NATIVE, "auto: no MJX model was built", "host")
    try:
        import jax

        platform = jax.default_backend()
    except Exception as e:  # noqa: BLE001 - no working JAX: native
        return Resolved(Impl.NATIVE, f"auto: no working JAX ({type(e).__name__})", "host")
    if platform != "gpu":
        return Resolved(Impl.NATIVE, f"auto: JAX runs on {platform}, native MuJoCo is faster there", platform)
    allowed = [i for i in faster if impl == "auto" or i.value == impl]
    pick = next((i for i in allowed if runnable(i)), None)
    if pick is None:
        why = "warp-lang is not installed" if allowed else f"MJX implementation {impl} was not measured faster here"
        return Resolved(Impl.NATIVE, f"auto: GPU but {why}; native MuJoCo", platform)
    return Resolved(pick, f"auto: GPU, MJX on {pick.value} was measured faster than native", platform)


def make(model, batch: int, impl: str | Impl, options: Options | NativeOptions | MjxOptions | WarpOptions | None = None) -> Sim:
    """The :class:`Sim` of ``batch`` worlds of MjModel ``model`` on implementation ``impl`` (a resolved name:
    "native" | "jax" | "warp"; see :func:`resolve`). ``options``: an :class:`Options` (its field for ``impl`` is
    used), the implementation's own option type, or None (defaults)."""
    try:
        impl = Impl(impl)
    except ValueError:
        raise ValueError(f"implementation {impl!r} unknown; valid: {', '.join(i.value for i in Impl)} (resolve a "
                         "backend name such as 'auto' or 'mujoco' with sim.backends.resolve first)") from None
    if batch < 1:
        raise ValueError(f"batch must be >= 1 world, got {batch}")
    kind = {Impl.NATIVE: NativeOptions, Impl.JAX: MjxOptions, Impl.WARP: WarpOptions}[impl]
    if options is None:
        options = kind()
    elif isinstance(options, Options):
        options = getattr(options, {Impl.NATIVE: "native", Impl.JAX: "mjx", Impl.WARP: "warp"}[impl])
    if not isinstance(options, kind):
        raise TypeError(f"implementation {impl.value} takes {kind.__name__} (or an Options), got {type(options).__name__}")
    if impl is Impl.NATIVE:
        from sim.backends import native

        return native.NativeSim(model, batch, options)
    if impl is Impl.JAX:
        from sim.backends import mjx_jax

        return mjx_jax.MjxSim(model, batch, options)
    from sim.backends import warp

    return warp.WarpSim(model, batch, options)
