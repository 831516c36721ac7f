"""Generate the SafePicking pile set: ``python -m experiments.gen_safepicking_piles out=DIR n=INT objects=primitives|ycb
seed=INT batch=INT ...`` (configs/gen_safepicking_piles.yaml).

Pile i (seed i of the job): ``objects_per_pile`` objects whose classes are drawn with replacement from the 7
SafePicking classes (``skills.safepicking.piles``: thesis ids and substitutes), dropped into a 0.4 x 0.4 m bin,
settled on native MuJoCo, the bin removed and settled again, top-down visibility per object. Output: the gen_piles
layout (``piles_{k:05d}.npz`` shards of ``sim.piles.PileResult`` arrays with the object-class ids, + ``manifest.json``);
shards are written atomically and a rerun with the same arguments continues with the missing ones. Read them with
``skills.safepicking.piles.load_piles(out, ids)``.

``backend`` (mujoco | mjx | auto) and ``mjx_collision`` (auto | grouped | mjx | warp) choose the physics through
``sim.backends.resolve`` (mjx on a GPU: ``backend=mjx mjx_collision=warp``); each shard's manifest record names the
implementation it ran on. The default is native MuJoCo on all CPU cores.
"""

from __future__ import annotations

import dataclasses
import time

from experiments import gen_piles, harness
from sim import scene
from skills.safepicking import piles as sp


def main(argv=None) -> dict:
    """``python -m experiments.gen_safepicking_piles key=value ...`` (``argv``: a list raises instead of exiting)."""
    return harness.main("gen_safepicking_piles", run, argv, resumable=True)


def run(cfg) -> dict:
    if not 0 <= cfg.first < cfg.n:
        raise ValueError(f"first must be in 0..n-1 (piles first..n-1 are made), got first={cfg.first}, n={cfg.n}; "
                         "e.g. n=10000 first=9000 makes the test range 9000-9999 alone")
    if cfg.n < 1 or cfg.batch < 1 or cfg.objects_per_pile < 1:
        raise ValueError(f"n, batch and objects_per_pile must be >= 1, got {cfg.n}, {cfg.batch}, {cfg.objects_per_pile}")
    params = dataclasses.replace(
        sp.DEFAULT_PARAMS, objects_per_pile=cfg.objects_per_pile, speed_threshold=cfg.speed_threshold,
        bin=scene.BinSpec(half_size=tuple(float(v) for v in cfg.bin_half_size), height=cfg.bin_height))
    if cfg.backend in ("auto", "mjx") and cfg.mjx_collision in ("auto", "warp"):
        from sim.backends.warp import leave_gpu_memory_for_warp

        leave_gpu_memory_for_warp()  # before JAX's first device use (as gen_piles)
    t0 = time.perf_counter()
    out = sp.generate_to_folder(cfg.out, cfg.n, cfg.objects, cfg.objects_dir, cfg.seed, cfg.batch, params,
                                nthread=cfg.nthread or None, backend=cfg.backend,
                                impl=gen_piles.mjx_impl(cfg.mjx_collision), options=gen_piles.backend_options(cfg),
                                first=cfg.first)
    m = sp.manifest(out)["items"]
    summary = {"out": str(out), "piles": sum(v["count"] for v in m.values()),
               "stable": sum(v["stable"] for v in m.values()), "seconds": time.perf_counter() - t0}
    print(f"{summary['piles']} piles in {out} ({summary['stable']} stable, {summary['seconds']:.1f} s)")
    return summary


if __name__ == "__main__":
    main()
