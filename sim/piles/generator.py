"""PileGenerator: the models of one object set, pile state helpers, simulators, and the pipeline entry points."""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import mujoco
import numpy as np

from sim import backends
from sim import scene as scn
from sim.piles import measure as _measure
from sim.piles import phases
from sim.piles.measure import PileResult
from sim.piles.sampling import PileParams, PileSpec, _class_geometry, _quat_to_mat, check_object_set, sample_pile_specs

PARK_ORIGIN = np.array([3.0, 3.0])  # xy of the first parked slot (m); slot s at +s m in x


def implementation(backend: str | backends.Impl) -> backends.Impl:
    """The :class:`sim.backends.Impl` named by ``backend`` ("native" / "mujoco", "jax", "warp"); ValueError naming
    the fix for anything else (e.g. "auto" or "mjx", which :func:`sim.backends.resolve` turns into one of them)."""
    if backend == "mujoco":
        return backends.Impl.NATIVE
    try:
        return backends.Impl(backend)
    except ValueError:
        raise ValueError(f"backend={backend!r} is not an implementation; valid: native (or mujoco), jax, warp. Resolve "
                         "a CLI name such as 'auto' or 'mjx' first with sim.backends.resolve(backend, impl), or call "
                         "sim.piles.generate_piles, which does.") from None


@dataclasses.dataclass
class PileGenerator:
    """Holds the models of one object set + params; call :meth:`run` on PileSpecs.

    ``physics`` (MjModel, no visuals, one slot per class, with bin) is what every backend steps;
    ``render_model`` (with visuals) shares its qpos layout. ``options``: how the backends compute
    (:class:`sim.backends.Options`: native threads, MJX collision mode and padding, Warp buffers, ...).
    ``backend`` arguments below are resolved implementation names: "native" (alias "mujoco") | "jax" | "warp"
    (``sim.backends.resolve`` maps the CLIs' "auto" / "mjx" onto them).
    """

    object_set: Any
    params: PileParams = PileParams()
    options: backends.Options = backends.Options()

    def __post_init__(self):
        check_object_set(self.object_set, self.params)
        p = self.params
        classes = self.object_set.classes
        self.physics, self.info = scn.build_scene(classes, bin=p.bin, options=p.options, visual=False, collision=p.collision)
        self._render_model = None
        self.geom = _class_geometry(self.object_set)
        self.slot_of_class = {int(c.class_id): s for s, c in enumerate(classes)}
        self._slot_lut = np.full(max(self.slot_of_class) + 1, -1, np.int64)
        for cid, s in self.slot_of_class.items():
            self._slot_lut[cid] = s
        S = len(classes)
        self.park_qpos = np.zeros((S, 7))
        self.park_qpos[:, 0] = PARK_ORIGIN[0] + np.arange(S)
        self.park_qpos[:, 1] = PARK_ORIGIN[1]
        self.park_qpos[:, 2] = -self.geom.min_z + 1e-3
        self.park_qpos[:, 3] = 1.0
        self.stats: dict[str, float] = {}

    @property
    def render_model(self) -> tuple[mujoco.MjModel, scn.SceneInfo]:
        if self._render_model is None:
            p = self.params
            self._render_model = scn.build_scene(self.object_set.classes, bin=p.bin, options=p.options, visual=True, collision=p.collision)
        return self._render_model

    # -- state helpers
    def full_qpos(self, class_ids: np.ndarray, quat: np.ndarray, pos: np.ndarray) -> np.ndarray:
        """(B, nq) qpos: pile objects (class_ids (B,N)) at (quat (B,N,4) wxyz, pos (B,N,3) m), others parked."""
        class_ids = np.asarray(class_ids)
        if class_ids.ndim != 2 or quat.shape != class_ids.shape + (4,) or pos.shape != class_ids.shape + (3,):
            raise ValueError(f"expected class_ids (B,N), quat (B,N,4), pos (B,N,3); got {class_ids.shape}, {quat.shape}, {pos.shape}")
        B, N = class_ids.shape
        q = np.tile(self.park_qpos, (B, 1, 1))
        slots = self._slots(class_ids)
        bi = np.repeat(np.arange(B), N)
        q[bi, slots.ravel(), :3] = pos.reshape(-1, 3)
        q[bi, slots.ravel(), 3:] = quat.reshape(-1, 4) / np.linalg.norm(quat.reshape(-1, 4), axis=1, keepdims=True)
        out = np.zeros((B, self.physics.nq))
        for s in range(self.info.n_slots):
            a = self.info.qpos_adr[s]
            out[:, a : a + 7] = q[:, s]
        return out

    def _slots(self, class_ids: np.ndarray) -> np.ndarray:
        """Model slot of each class id (same shape); ValueError naming unknown ids."""
        c = np.asarray(class_ids, dtype=np.int64)
        lut = self._slot_lut
        ok = (c >= 0) & (c < len(lut))
        slots = np.where(ok, lut[np.clip(c, 0, len(lut) - 1)], -1)
        if np.any(slots < 0):
            bad = sorted(set(c[slots < 0].tolist()))
            raise ValueError(f"class id(s) {bad} not in object set {self.object_set.name!r} (ids {list(self.object_set.ids)})")
        return slots

    def object_poses(self, qpos: np.ndarray, class_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """quat (B,N,4), pos (B,N,3) of the pile objects from (B, nq) qpos."""
        slots = self._slots(class_ids)
        adr = self.info.qpos_adr[slots]  # (B, N)
        idx = adr[..., None] + np.arange(7)
        q7 = np.take_along_axis(qpos[:, None, :], idx.reshape(len(qpos), -1)[:, None, :], 2).reshape(*adr.shape, 7)
        return q7[..., 3:], q7[..., :3]

    def object_speeds(self, qvel: np.ndarray, class_ids: np.ndarray) -> np.ndarray:
        """(B, N) speed bound |v| + |w| r (m/s) of the pile objects."""
        slots = self._slots(class_ids)
        adr = self.info.dof_adr[slots]
        idx = (adr[..., None] + np.arange(6)).reshape(len(qvel), -1)
        v6 = np.take_along_axis(qvel, idx, 1).reshape(*adr.shape, 6)
        r = self.geom.origin_radius[slots]
        return np.linalg.norm(v6[..., :3], axis=-1) + np.linalg.norm(v6[..., 3:], axis=-1) * r

    def centers(self, quat: np.ndarray, pos: np.ndarray, class_ids: np.ndarray) -> np.ndarray:
        """(B, N, 3) world position of each object's centre."""
        c = self.geom.center[self._slots(class_ids)]
        return pos + np.einsum("...ij,...j->...i", _quat_to_mat(quat), c)

    def inside(self, centers: np.ndarray) -> np.ndarray:
        p = self.params
        lim = np.asarray(p.bin.half_size) + p.region_margin
        rel = np.abs(centers[..., :2] - np.asarray(p.bin.center))
        return np.all(rel <= lim, axis=-1) & (centers[..., 2] > -0.01) & np.all(np.isfinite(centers), -1)

    # -- simulation

    # -- simulation
    def make_sim(self, backend: str, B: int, nthread: int | None = None, compiler_options: dict | None = None,
                 contacts_every: int = 0) -> backends.Sim:
        """Batch simulator of B piles on implementation ``backend`` with ``self.options``; ``nthread``,
        ``compiler_options`` and ``contacts_every`` (native: see :class:`sim.backends.NativeOptions`) override them."""
        impl, o = implementation(backend), self.options
        if contacts_every and impl is not backends.Impl.NATIVE:
            raise ValueError("contacts_every is a native-backend (mujoco) option")
        if impl is backends.Impl.NATIVE:
            opts = dataclasses.replace(o.native, nthread=nthread or o.native.nthread,
                                       contacts_every=contacts_every or o.native.contacts_every)
        else:
            opts = o.mjx if impl is backends.Impl.JAX else o.warp
            if compiler_options is not None:
                opts = dataclasses.replace(opts, compiler_options=compiler_options)
        return backends.make(self.physics, B, impl, opts)

    def _sim_for(self, sim, n: int, backend: str, nthread, compiler_options, need: str):
        """(simulator for ``n`` worlds, whether it is ours to close): ``sim`` checked, or a new one."""
        if sim is None:
            return self.make_sim(backend, n, nthread, compiler_options), True
        if sim.batch != n:
            raise ValueError(f"simulator was made for {sim.batch} worlds, {need}")
        return sim, False

    def _check_spec(self, spec: PileSpec) -> tuple[int, int]:
        """(B, N) of ``spec``; ValueError for a wrong object count or NaN/inf poses."""
        B, N = spec.class_ids.shape
        if N != self.params.objects_per_pile:
            raise ValueError(f"spec has {N} objects per pile, params say {self.params.objects_per_pile}")
        if not (np.all(np.isfinite(spec.quat)) and np.all(np.isfinite(spec.pos))):
            raise ValueError("pile spec has NaN/inf poses")
        return B, N

    def simulate(self, spec: PileSpec, backend: str = "mujoco", nthread: int | None = None, sim=None,
                 compiler_options: dict | None = None, slots: int | None = None, on_chunk=None):
        """Drop + settle + region retries (:func:`sim.piles.phases.simulate_batch`). Returns (spec_final,
        qpos (B,nq), dict of per-pile diagnostics).

        ``sim``: a simulator from :meth:`make_sim` for ``len(spec)`` piles to reuse (else one is made).
        ``slots``: stream the piles through that many worlds instead (:meth:`simulate_stream`, same results;
        ``on_chunk`` is its progress callback)."""
        if slots is not None:
            return self.simulate_stream(spec, slots, backend, nthread, compiler_options, sim=sim, on_chunk=on_chunk)
        if on_chunk is not None:
            raise ValueError("on_chunk needs slots (streaming): batch mode finishes all piles at once")
        B, _ = self._check_spec(spec)
        sim, own = self._sim_for(sim, B, backend, nthread, compiler_options, f"spec has {B} piles")
        try:
            return phases.simulate_batch(self, spec, sim)
        finally:
            if own:
                sim.close()

    def simulate_stream(self, spec: PileSpec, slots: int, backend: str = "mujoco", nthread: int | None = None,
                        compiler_options: dict | None = None, sim=None, on_chunk=None):
        """:meth:`simulate` with the piles streamed through ``slots`` simulated worlds
        (:func:`sim.piles.phases.simulate_stream`); same returns.

        A world whose pile has finished (settled or out of steps after its last retry) takes the next pile of
        ``spec`` at the next chunk, and each pile moves through its own phases (drop with the bin, bin removed,
        settle, region retry) instead of waiting for the whole batch at every phase boundary. MJX steps every world
        of its batch each chunk (settled ones frozen), so in batch mode it computes up to all ``drop_steps +
        settle_steps`` per attempt for every pile; streaming keeps its worlds busy with unfinished piles.
        Per pile this is the same computation as :meth:`simulate` (same chunks, phase limits, retries and
        resampling; worlds are independent), so the results equal batch mode's (test: native, bit for bit).
        ``stop_fraction`` does not apply (nothing waits for the slowest pile). ``sim``: a simulator from
        :meth:`make_sim` for ``min(slots, len(spec))`` worlds to reuse (else one is made and closed).

        ``self.stats["timeline"]`` (chunks, 3): seconds since the start, piles finished and piles started after each
        chunk (:func:`sim.piles.steady_piles_per_s` reads the rate of an endless stream from it).

        ``on_chunk(spec, qpos, diag, finished)``, if given, is called after every chunk in which piles finished:
        the current spec (objects re-sampled so far), qpos (B, nq) of the finished piles, the diagnostics dict of the
        return value so far and ``finished`` (B,) bool. Rows where ``finished`` is set are final, so a long job can
        write its results in parts while the stream goes on (``experiments.gen_piles`` streams a whole job)."""
        B, _ = self._check_spec(spec)
        if slots < 1:
            raise ValueError(f"slots must be >= 1, got {slots}")
        S = min(int(slots), B)
        sim, own = self._sim_for(sim, S, backend, nthread, compiler_options,
                                 f"streaming {B} piles through {slots} slots needs {S}")
        try:
            return phases.simulate_stream(self, spec, sim, on_chunk)
        finally:
            if own:
                sim.close()

    # -- measuring (sim.piles.measure)
    def penetration(self, qpos: np.ndarray, class_ids: np.ndarray) -> np.ndarray:
        """(B,) deepest penetration (m, >= 0) of contacts touching a pile object, bin removed."""
        return _measure.penetration(self, qpos, class_ids)

    def visibility(self, qpos: np.ndarray, class_ids: np.ndarray, renderer: mujoco.Renderer | None = None) -> np.ndarray:
        """(B, N) visible / alone pixel ratio of each object seen by camera ``top`` (0 when fully hidden)."""
        return _measure.visibility(self, qpos, class_ids, renderer)

    def measure(self, spec: PileSpec, qpos: np.ndarray, diag: dict, render: bool = True) -> PileResult:
        """PileResult from the output of :meth:`simulate` (poses, region, penetration, visibility)."""
        return _measure.measure(self, spec, qpos, diag, render)

    def render_rgb(self, result: PileResult, rows: Sequence[int], size: int = 256) -> np.ndarray:
        """(len(rows), size, size, 3) uint8 top-down RGB renders of settled piles (bin removed)."""
        return _measure.render_rgb(self, result, rows, size)

    def run(self, spec: PileSpec, backend: str = "mujoco", render: bool = True, nthread: int | None = None, sim=None,
            compiler_options: dict | None = None, slots: int | None = None) -> PileResult:
        """Simulate the piles of ``spec`` and measure them (see :meth:`simulate` for the arguments)."""
        spec, qpos, diag = self.simulate(spec, backend=backend, nthread=nthread, sim=sim, compiler_options=compiler_options,
                                         slots=slots)
        return self.measure(spec, qpos, diag, render=render)


def generate_piles(object_set, n: int, seed: int, params: PileParams = PileParams(), backend: str = "mujoco",
                   start: int = 0, render: bool = True, nthread: int | None = None,
                   options: backends.Options = backends.Options(), impl: str = "auto") -> PileResult:
    """Piles ``start..start+n-1`` of job ``seed``: sample specs, settle on ``backend``, measure.

    backend: "mujoco" | "mjx" (MJX ``impl``: "auto" | "jax" | "warp") | "auto" (the measured faster one here,
    :func:`sim.backends.resolve`: on a GPU with warp-lang, MJX on MuJoCo Warp; else native)."""
    from sim.piles.rates import GPU_FASTER

    r = backends.resolve(backend, impl, gpu_faster=GPU_FASTER)
    gen = PileGenerator(object_set, params, options)
    return gen.run(sample_pile_specs(object_set, n, seed, params, start=start), backend=r.impl, render=render,
                   nthread=nthread)
