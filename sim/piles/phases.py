"""How piles are driven through their phases: drop with the bin, bin removed, settle, region retry.

Each phase runs in chunks of ``chunk_steps``; after each chunk of the drop phase a pile whose max object speed is
below ``speed_threshold`` has its bin removed. In the settle phase that speed criterion starts an *at-rest check*
(:mod:`sim.piles.rest`: the state is recorded and the pile simulated ``rest_seconds`` further; if every object moved
less than ``rest_translation`` and turned less than ``rest_rotation_deg``, the pile is *settled* at the recorded
state and frozen (no longer stepped), else it keeps settling and checks again; ``rest_seconds=0``: settled once below
the speed threshold). A phase's step cap (``drop_steps`` / ``settle_steps``) counts the checks' steps. Speed of an
object = ``|v_origin| + |omega| * r`` with ``r`` the largest distance of a hull vertex from the body origin: an upper
bound of the speed of any point of the object. Piles with objects outside the region get those objects re-sampled and the WHOLE pile is re-simulated
from the drop (objects are never re-dropped into a spread pile, where re-inserting the bin walls would cut through
objects), at most ``max_retries`` times.

Two drivers of the same per-pile computation, on any :class:`sim.backends.Sim`:

* :func:`simulate_batch`: all piles of the batch go through each phase together (:func:`settle_phase`); a phase
  stops when all piles are settled (or ``stop_fraction`` of them) or its step cap is reached.
* :func:`simulate_stream`: the piles stream through the simulator's worlds, each pile through its own phases; a
  world whose pile has finished takes the next pile at the next chunk. Same per-pile results as batch mode.

Both return (spec with re-sampled objects, final qpos (B, nq), diagnostics: a dict of :data:`DIAG_KEYS` to (B,)
arrays) and set ``gen.stats``.
"""

from __future__ import annotations

import time

import numpy as np

from sim import scene as scn
from sim.piles.rest import _RestCheck
from sim.piles.sampling import PileSpec, resample

# per-pile diagnostics of simulate_batch / simulate_stream (each (B,)): what sim.piles.measure.measure reads
DIAG_KEYS = ("steps", "replaced", "retries", "max_speed", "at_rest", "rest_checks", "rest_translation", "rest_rotation")


def _sim_stats(sim, t0: float) -> dict:
    """Timing / cost record of a finished simulation (``PileGenerator.stats``)."""
    return {"sim_s": time.perf_counter() - t0, **sim.stats()}


def settle_phase(gen, sim, active: np.ndarray, class_ids, max_steps: int, steps: np.ndarray,
                 rest: _RestCheck | None = None):
    """Step the piles ``active`` (B,) of ``sim`` in whole chunks of ``chunk_steps`` until each one is settled (then
    frozen), ``max_steps`` are done, or ``stop_fraction`` of them is settled. Settled: max object speed below
    ``speed_threshold`` or, with ``rest`` (the settle phase), once its at-rest check passed. ``steps`` (B,) counts
    each pile's steps (updated in place). Returns (B,) the max object speed after each pile's last chunk."""
    p = gen.params
    active = active.copy()
    if rest is not None:
        rest.reset(np.flatnonzero(active), np.flatnonzero(active))
    n0 = int(active.sum())
    done = 0
    speed = np.zeros(len(active))
    while active.any() and done < max_steps:
        n = p.chunk_steps  # always whole chunks (one compiled MJX program); caps round up to chunks
        sim.advance(n, active)
        steps[active] += n
        done += n
        qpos, qvel = sim.get()
        sp = gen.object_speeds(qvel, class_ids).max(1)
        speed = np.where(active, sp, speed)
        if rest is None:
            active &= ~(sp < p.speed_threshold)
        else:
            w = np.flatnonzero(active)
            settled, restart = rest.update(w, w, qpos[w], qvel[w], sp[w], class_ids[w], np.full(len(w), max_steps - done))
            active[w[settled]] = False
            if restart is not None:
                sim.set_state(*restart)
        if n0 - active.sum() >= p.stop_fraction * n0:  # stop_fraction < 1: do not wait for the last piles
            break
    return speed


def simulate_batch(gen, spec: PileSpec, sim):
    """Batch mode: every pile of ``spec`` in world ``i`` of ``sim`` (``sim.batch == len(spec)``)."""
    p = gen.params
    B = len(spec)
    t0 = time.perf_counter()
    steps = np.zeros(B, np.int64)
    replaced = np.zeros(B, np.int32)
    retries = np.zeros(B, np.int32)
    need = np.ones(B, bool)
    nv, nm = gen.physics.nv, gen.physics.nmocap
    bin_in = np.zeros((B, nm, 3))
    bin_in[:, gen.info.bin_mocap_id, :2] = p.bin.center
    bin_out = np.zeros((B, nm, 3))
    bin_out[:, gen.info.bin_mocap_id] = scn.BIN_AWAY
    speed = np.zeros(B)
    rest = _RestCheck(gen, B, B, bin_out[0])
    for attempt in range(p.max_retries + 1):
        rows = np.nonzero(need)[0]
        sim.set_state(rows, gen.full_qpos(spec.class_ids[rows], spec.quat[rows], spec.pos[rows]), np.zeros((len(rows), nv)), bin_in[rows])
        settle_phase(gen, sim, need, spec.class_ids, p.drop_steps, steps)
        qpos, qvel = sim.get()
        sim.set_state(rows, qpos[rows], qvel[rows], bin_out[rows])
        sp = settle_phase(gen, sim, need, spec.class_ids, p.settle_steps, steps, rest)
        speed = np.where(need, sp, speed)
        qpos, _ = rest.final(np.arange(B), np.arange(B), *sim.get())
        quat, pos = gen.object_poses(qpos, spec.class_ids)
        outside = ~gen.inside(gen.centers(quat, pos, spec.class_ids))
        need = outside.any(1)
        if not need.any() or attempt == p.max_retries:
            break
        retries += need
        replaced += outside.sum(1).astype(np.int32)
        spec = resample(spec, np.nonzero(need)[0], outside, attempt + 1, gen.object_set, p)
    qpos, qvel = rest.final(np.arange(B), np.arange(B), *sim.get())
    speed = gen.object_speeds(qvel, spec.class_ids).max(1)
    gen.stats = _sim_stats(sim, t0)
    return spec, qpos, {"steps": steps, "replaced": replaced, "retries": retries, "max_speed": speed, **rest.diag()}


def simulate_stream(gen, spec: PileSpec, sim, on_chunk=None):
    """Streaming: the piles of ``spec`` through the ``sim.batch`` worlds of ``sim`` (see ``PileGenerator.simulate_stream``
    for ``on_chunk`` and ``gen.stats["timeline"]``)."""
    p = gen.params
    B, S = len(spec), sim.batch
    t0 = time.perf_counter()
    nv, nm = gen.physics.nv, gen.physics.nmocap
    bin_in = np.zeros((nm, 3))
    bin_in[gen.info.bin_mocap_id, :2] = p.bin.center
    bin_out = np.zeros((nm, 3))
    bin_out[gen.info.bin_mocap_id] = scn.BIN_AWAY
    steps, replaced, retries = np.zeros(B, np.int64), np.zeros(B, np.int32), np.zeros(B, np.int32)
    final_q, final_speed = np.zeros((B, gen.physics.nq)), np.zeros(B)
    finished = np.zeros(B, bool)
    rest = _RestCheck(gen, S, B, bin_out)
    diag = {"steps": steps, "replaced": replaced, "retries": retries, "max_speed": final_speed, **rest.diag()}  # in place
    pile = np.full(S, -1)  # pile of each world (-1: idle)
    phase = np.zeros(S, np.int8)  # 0: drop with the bin, 1: settle without it
    done_steps = np.zeros(S, np.int64)  # steps of the current phase

    updates: list[tuple] = []  # this chunk's world restarts, sent to the simulator as one set_state

    def start(worlds: np.ndarray, piles_: np.ndarray):  # (re)drop piles_ in worlds
        updates.append((worlds, gen.full_qpos(spec.class_ids[piles_], spec.quat[piles_], spec.pos[piles_]),
                        np.zeros((len(worlds), nv)), np.repeat(bin_in[None], len(worlds), 0)))
        pile[worlds], phase[worlds], done_steps[worlds] = piles_, 0, 0
        rest.reset(worlds, piles_)

    def flush():  # the worlds of one chunk's updates are distinct (each world ends one phase per chunk)
        if updates:
            sim.set_state(*(np.concatenate(x) for x in zip(*updates)))
            updates.clear()

    advance_s, n_fin, timeline = 0.0, 0, []  # timeline: (s since start, piles finished, piles started) per chunk
    chunks = 0
    start(np.arange(S), np.arange(S))
    nxt = S  # next pile of spec to start
    while (pile >= 0).any():
        if chunks:  # the previous chunk, after its finished piles were refilled
            timeline.append((time.perf_counter() - t0, n_fin, nxt))
        chunks += 1
        flush()
        active = pile >= 0
        ta = time.perf_counter()
        sim.advance(p.chunk_steps, active)
        advance_s += time.perf_counter() - ta
        w = np.flatnonzero(active)
        steps[pile[w]] += p.chunk_steps
        done_steps[w] += p.chunk_steps
        qpos, qvel = sim.get()
        sp = gen.object_speeds(qvel[w], spec.class_ids[pile[w]]).max(1)
        limit = np.where(phase[w] == 0, p.drop_steps, p.settle_steps)
        calm = sp < p.speed_threshold  # drop phase: bin away; settle phase: at rest (the at-rest check)
        s1 = np.flatnonzero(phase[w] == 1)
        calm[s1], restart = rest.update(w[s1], pile[w[s1]], qpos[w[s1]], qvel[w[s1]], sp[s1],
                                        spec.class_ids[pile[w[s1]]], limit[s1] - done_steps[w[s1]])
        if restart is not None:  # worlds that go on (steps left for a whole check): distinct from the refills
            updates.append(restart)
        ended = w[calm | (done_steps[w] >= limit)]
        in_drop = phase[ended] == 0
        dropped, settled = ended[in_drop], ended[~in_drop]
        if dropped.size:  # bin away, keep the velocities
            updates.append((dropped, qpos[dropped], qvel[dropped], np.repeat(bin_out[None], dropped.size, 0)))
            phase[dropped], done_steps[dropped] = 1, 0
        if not settled.size:
            continue
        pl = pile[settled]
        qs, vs = rest.final(settled, pl, qpos[settled], qvel[settled])
        quat, pos = gen.object_poses(qs, spec.class_ids[pl])
        outside = ~gen.inside(gen.centers(quat, pos, spec.class_ids[pl]))
        again = outside.any(1) & (retries[pl] < p.max_retries)
        if again.any():  # resample the outside objects and drop the whole pile again in the same world
            ra = pl[again]
            mask = np.zeros(spec.class_ids.shape, bool)
            mask[ra] = outside[again]
            replaced[ra] += outside[again].sum(1).astype(np.int32)
            retries[ra] += 1
            for r in np.unique(retries[ra]):  # resampling is seeded by (seed, pile, retry)
                rows = ra[retries[ra] == r]
                spec = resample(spec, rows, mask, int(r), gen.object_set, p)
            start(settled[again], ra)
        fin, fw = pl[~again], settled[~again]
        if not fin.size:
            continue
        final_q[fin] = qs[~again]
        final_speed[fin] = gen.object_speeds(vs[~again], spec.class_ids[fin]).max(1)
        finished[fin] = True
        n_fin += fin.size
        pile[fw] = -1
        k = min(len(fw), B - nxt)
        if k:
            start(fw[:k], np.arange(nxt, nxt + k))
            nxt += k
        if on_chunk is not None:
            on_chunk(spec, final_q, diag, finished)
    st = _sim_stats(sim, t0)  # host_s: the loop's own work (reads, settle checks, refills), not stepping
    timeline.append((st["sim_s"], n_fin, nxt))
    gen.stats = {**st, "slots": S, "advance_s": advance_s, "host_s": st["sim_s"] - advance_s,
                 "timeline": np.asarray(timeline, np.float64)}
    return spec, final_q, diag
