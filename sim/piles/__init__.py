"""Batched pile generation: drop objects into a temporary bin, settle, remove the bin, settle again.

Pipeline (MoreFusion thesis data generation), one concern a module:

1. :mod:`sim.piles.sampling` (host numpy, backend independent): :class:`PileParams`, :func:`sample_pile_specs`
   (pile ``i`` of job ``seed`` from ``np.random.default_rng([seed, i])``: distinct classes, uniform SO(3)
   orientations, stacked drop layers), :func:`batch_composition`, re-sampling of objects that end outside.
2. :mod:`sim.piles.phases`: the drop phase with the bin (mocap walls) present, then the bin is moved away
   (``scene.BIN_AWAY``) and the pile settles again, in chunks with settled piles frozen, and region retries;
   a pile is settled only once :mod:`sim.piles.rest`'s at-rest check passed (:func:`rest_motion`: simulated
   ``rest_seconds`` further, every object moved less than ``rest_translation`` / ``rest_rotation_deg``);
   batch mode (:func:`~sim.piles.phases.simulate_batch`) or streamed through fewer worlds
   (:func:`~sim.piles.phases.simulate_stream`). Runs on any :class:`sim.backends.Sim`.
3. :mod:`sim.piles.measure`: region check (an object is *inside* when its centre lies within the bin footprint +
   ``region_margin`` and above the floor), penetration, top-down visibility, :class:`PileResult`.
4. :mod:`sim.piles.generator`: :class:`PileGenerator` (models, state layout, simulators) and :func:`generate_piles`.
5. :mod:`sim.piles.workers`: :class:`PileWorkers`, measuring and sampling in spawned processes.
6. :mod:`sim.piles.rates`: batch / stream sizes per backend (:func:`default_batch`, :func:`default_slots`) and
   :func:`steady_piles_per_s`.

Model design: MJX needs one model for the whole batch. Default (``composition="per_pile"`` in the CLIs): the physics
model has ONE SLOT PER CLASS of the object set (``sim.scene.build_scene(object_set.classes, visual=False)``); a pile
uses ``objects_per_pile`` distinct classes and the unused slots are parked upright on the floor far from the bin,
1 m apart (``PARK_ORIGIN``), touching nothing but the floor. Every backend steps the very same ``MjModel``, so their
difference is the solver implementation only. MJX-JAX has no dynamic broadphase and allocates constraint rows for
every candidate pair; its collision runs through ``sim.backends.grouped_collision`` by default. Lever
``composition="per_batch"`` (:func:`batch_composition`): one class combination per batch, a model with only those
N objects (no parked slots), one compile per combination. Backends, their options and "auto": :mod:`sim.backends`;
measured rates and backend agreement: experiments/README.md.

Units: metres, seconds, radians; quaternions (w, x, y, z), poses ``T_world_obj`` of the object frame.
"""

from sim.backends.options import PAD_MODES, WARP_CONTACTS_PER_OBJECT, WARP_GRAPH_MODES
from sim.piles.generator import PARK_ORIGIN, PileGenerator, generate_piles, implementation
from sim.piles.measure import PileResult
from sim.piles.phases import DIAG_KEYS, settle_phase, simulate_batch, simulate_stream
from sim.piles.rates import GPU_FASTER, WARP_STREAM_FACTOR, WARP_STREAM_WORLDS, default_batch, default_slots, steady_piles_per_s
from sim.piles.rest import rest_motion
from sim.piles.sampling import _quat_to_mat  # noqa: F401 - wxyz -> rotation matrix, used by tests and scripts
from sim.piles.sampling import PileParams, PileSpec, batch_composition, check_object_set, resample, sample_pile_specs
from sim.piles.workers import PileWorkers, WorkerJob

__all__ = ["DIAG_KEYS", "GPU_FASTER", "PARK_ORIGIN", "PAD_MODES", "WARP_CONTACTS_PER_OBJECT", "WARP_GRAPH_MODES", "WARP_STREAM_FACTOR",
           "WARP_STREAM_WORLDS", "PileGenerator", "PileParams", "PileResult", "PileSpec", "PileWorkers", "WorkerJob",
           "batch_composition", "check_object_set", "default_batch", "default_slots", "generate_piles",
           "implementation", "resample", "rest_motion", "sample_pile_specs", "settle_phase", "simulate_batch", "simulate_stream",
           "steady_piles_per_s"]
