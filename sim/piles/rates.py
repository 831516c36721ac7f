"""Batch and stream sizes per backend (what the measurements in experiments/README.md favour), and the steady rate
of a stream.

MuJoCo Warp is fast only in large batches, and streaming (``slots``) keeps its worlds busy with unfinished piles (in
batch mode MJX steps frozen piles and waits for the slowest pile at every phase boundary). Native MuJoCo steps only
unsettled piles and its rate does not depend on the batch (rollouts of at most 256 piles over its threads), so its
shards stay small (finished work is saved often). MJX on a CPU runs hundreds of times slower than native: small
shards there. Measured rates: experiments/README.md.
"""

from __future__ import annotations

import numpy as np

from sim.backends import Impl

GPU_FASTER = (Impl.WARP,)  # MJX implementations measured faster than native for piles on a GPU (MJX-JAX was slower
# than native on every device measured; experiments/README.md)
WARP_STREAM_WORLDS = 6144  # worlds that MJX on Warp streams its piles through on a GPU (default_slots)
WARP_STREAM_FACTOR = 8  # piles per world in one Warp call (default_batch = this x WARP_STREAM_WORLDS)


def _impl(impl) -> Impl:
    try:
        return Impl(impl)
    except ValueError:
        raise ValueError(f"implementation {impl!r}: expected a resolved one, {', '.join(i.value for i in Impl)} "
                         "(sim.backends.resolve)") from None


def default_batch(impl: str | Impl, platform: str = "gpu", composition: str = "per_batch") -> int:
    """Piles per backend call (gen_piles: per shard) for resolved implementation ``impl`` on JAX platform
    ``platform`` (e.g. ``jax.default_backend()``); ``composition``: "per_batch" (a model per shard, so each shard
    is its own stream) or "per_pile" (one model for the job, which gen_piles streams as a whole, across shard
    boundaries).

    Warp: WARP_STREAM_FACTOR x WARP_STREAM_WORLDS piles when each shard is its own stream; a per-pile job streams as
    a whole, so its shard size does not change the rate: WARP_STREAM_WORLDS piles per shard, measured and written
    while the stream goes on (a crash loses at most one). MJX-JAX on a GPU: 1024 (its rate was flat from there).
    Native, or MJX off a GPU: 32."""
    impl = _impl(impl)
    if composition not in ("per_batch", "per_pile"):
        raise ValueError(f"composition={composition!r} unknown; valid: per_batch, per_pile")
    if impl is Impl.NATIVE or platform != "gpu":
        return 32
    if impl is Impl.JAX:
        return 1024
    return WARP_STREAM_WORLDS if composition == "per_pile" else WARP_STREAM_FACTOR * WARP_STREAM_WORLDS


def default_slots(impl: str | Impl, platform: str = "gpu") -> int | None:
    """Worlds to stream a call's piles through (``slots`` of ``PileGenerator.simulate``), None for batch mode.

    MJX on Warp on a GPU: WARP_STREAM_WORLDS. Native MuJoCo steps only unsettled piles, so streaming gains it
    nothing; MJX-JAX's streaming is not measured: batch mode."""
    return WARP_STREAM_WORLDS if _impl(impl) is Impl.WARP and platform == "gpu" else None


def steady_piles_per_s(timeline: np.ndarray, slots: int) -> float | None:
    """Piles/s of a stream that does not end, from ``PileGenerator.stats["timeline"]`` (K, 3) of a streamed run
    (seconds, piles finished, piles started) through ``slots`` worlds.

    A finite stream starts with every world on a fresh pile (nothing finishes for a while) and ends with worlds
    emptying as the piles run out. From the first chunk after which ``slots`` piles have finished (the worlds hold
    piles of every age) to the chunk after which the final pile started (no world was idle before it) it runs as a
    long job does, e.g. gen_piles streaming a whole job. Returns finished piles / seconds over that window, None when
    the run is too short to have one (fewer than about 2 x slots piles)."""
    tl = np.asarray(timeline, np.float64)
    if tl.ndim != 2 or tl.shape[1] != 3 or len(tl) < 2:
        raise ValueError(f"timeline must be (K >= 2, 3) (seconds, finished, started), got {tl.shape}")
    t, fin, started = tl.T
    if np.any(np.diff(t) < 0) or np.any(np.diff(fin) < 0) or np.any(np.diff(started) < 0):
        raise ValueError("timeline columns must be non-decreasing")
    full = np.flatnonzero(fin >= slots)
    if not full.size or started[0] >= started[-1]:  # never filled, or nothing started after the first wave
        return None
    i1, i2 = full[0], int(np.argmax(started >= started[-1]))
    if i2 <= i1 or t[i2] <= t[i1]:
        return None
    return float((fin[i2] - fin[i1]) / (t[i2] - t[i1]))
