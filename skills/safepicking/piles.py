"""SafePicking pile set: 8 objects per pile, classes drawn WITH replacement from 7 classes, settled in a
0.4 x 0.4 m bin that is then removed, top-down visibility per object; pile i from seed i.

Classes (``CLASS_MAP``: SafePicking class = the thesis' YCB id, used for the observation one-hot
``skills.safepicking.observation.CLASS_IDS``; object class = the class of our object set that stands for it):

==========  =====================  =========================  ===================================
thesis id   thesis object          ``ycb`` set (../shared)    ``primitives`` set (default)
==========  =====================  =========================  ===================================
2           003_cracker_box        003_cracker_box (2)        003_cracker_box (2)
3           004_sugar_box          004_sugar_box (3)          004_sugar_box (3)
5           006_mustard_bottle     006_mustard_bottle (5)     006_mustard_bottle (5)
11          019_pitcher_base       002_master_chef_can (1)    025_mug (14): a handled vessel
12          021_bleach_cleanser    010_potted_meat_can (9)    002_master_chef_can (1): tall, heavy
15          035_power_drill        035_power_drill (15)       035_power_drill (15)
16          036_wood_block         008_pudding_box (7)        036_wood_block (16)
==========  =====================  =========================  ===================================

The substitutes are the closest shapes ../shared/ycb/models has (it lacks pitcher, bleach and wood block);
their masses are their own YCB masses, not the thesis objects'.

With replacement vs ``sim.piles``: ``sim.piles.sample_pile_specs`` draws DISTINCT classes per pile (one model slot
per class). Rather than changing that package (split into modules concurrently), this module uses only its
public names: the generator's object set holds ``objects_per_pile`` *copies* of each class (copy k of class c has
id ``c + COPY_STRIDE * k``, same geometry and mass), pile i draws its classes i.i.d. from
``np.random.default_rng([seed, i, 4099])`` and takes the next unused copy of each, and
``piles.sample_pile_specs`` on exactly those copies gives the drop layout; ``piles.PileGenerator.run`` settles and
measures. Saved class ids are the object-class ids (copies folded back).

Storage (CLI: ``experiments/gen_safepicking_piles.py``): the gen_piles layout (``piles_{k:05d}.npz`` shards of ``PileResult`` arrays + ``manifest.json`` via
``sim.io.ShardedOutput``), written by :func:`generate_to_folder` (resumable: finished shards are skipped) and read
by :func:`load_piles` (folder -> {pile id: Pile}). Split: ids 0-8999 train, 9000-9999 test (``TRAIN_IDS``,
``TEST_IDS``). Physics: the scene defaults plus ``NOSLIP_ITERATIONS`` noslip solver passes, in the generator and in
``skills.safepicking.env.PickingEnv`` alike, so a pile that passed the at-rest check (``stable``) is at rest in the
episode's model too; without noslip, soft contacts let resting objects creep, so many piles failed the at-rest check and
kept creeping during the episodes. The manifest records the passes (a folder made
with other physics is not resumed into). Poses are world poses of the bin frame (bin centred at the origin); the environment adds
``PILE_OFFSET`` (0.5, 0, 0) m, in front of the robot, as the design does.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Iterable

import numpy as np

from sim import backends
from sim import io as sio
from sim import objects as sobj
from sim import piles, scene

THESIS_IDS = (2, 3, 5, 11, 12, 15, 16)
CLASS_MAP = {  # object set -> {thesis id: object class id}
    "primitives": {2: 2, 3: 3, 5: 5, 11: 14, 12: 1, 15: 15, 16: 16},
    "ycb": {2: 2, 3: 3, 5: 5, 11: 1, 12: 9, 15: 15, 16: 7},
}
COPY_STRIDE = 100
OBJECTS_PER_PILE = 8
TRAIN_IDS = range(0, 9000)
TEST_IDS = range(9000, 10000)
PILE_OFFSET = np.array([0.5, 0.0, 0.0])  # m, world position of the pile frame's origin in the environment
NOSLIP_ITERATIONS = 10  # noslip solver passes of the piles' physics and the picking env (module doc)
DEFAULT_PARAMS = piles.PileParams(objects_per_pile=OBJECTS_PER_PILE, bin=scene.BinSpec(half_size=(0.2, 0.2), height=0.25),
                                  options=scene.SceneOptions(noslip_iterations=NOSLIP_ITERATIONS))


@dataclasses.dataclass(frozen=True)
class Pile:
    """One settled pile. class_ids (N,) object-class ids; quat (N, 4) wxyz; pos (N, 3) m (pile frame);
    visibility (N,) top-down visible fraction; stable: settled below the speed threshold."""

    index: int
    class_ids: np.ndarray
    quat: np.ndarray
    pos: np.ndarray
    visibility: np.ndarray
    stable: bool


def object_set(name: str = "primitives", objects_dir: str | None = None):
    """The 7-class set of object set ``name`` ("primitives" | "ycb"), in thesis-id order."""
    if name not in CLASS_MAP:
        raise ValueError(f"SafePicking piles need object set 'primitives' or 'ycb', got {name!r}")
    base = sobj.load_object_set(name, objects_dir)
    return base.subset([CLASS_MAP[name][t] for t in THESIS_IDS], name=f"safepicking-{name}")


def thesis_ids(class_ids, set_name: str = "primitives") -> np.ndarray:
    """Thesis (observation) class ids of object-class ids (same shape)."""
    inv = {v: k for k, v in CLASS_MAP[set_name].items()}
    c = np.asarray(class_ids)
    bad = sorted(set(c.ravel().tolist()) - set(inv))
    if bad:
        raise ValueError(f"class ids {bad} are not SafePicking classes of set {set_name!r} ({sorted(inv)})")
    return np.vectorize(inv.get, otypes=[np.int32])(c) if c.size else c.astype(np.int32)


def copies_set(oset, copies: int):
    """Object set with ``copies`` copies of each class of ``oset`` (ids ``c + COPY_STRIDE * k``)."""
    if max(oset.ids) >= COPY_STRIDE:
        raise ValueError(f"class ids must be < {COPY_STRIDE} to be copied, got {oset.ids}")
    cl = [dataclasses.replace(c, class_id=c.class_id + COPY_STRIDE * k, name=f"{c.name}#{k}")
          for k in range(copies) for c in oset.classes]
    return sobj.ObjectSet(f"{oset.name}x{copies}", tuple(cl))


def draw_classes(oset, n_objects: int, seed: int, index: int) -> np.ndarray:
    """(n_objects,) class ids of pile ``index`` of job ``seed``, i.i.d. uniform over ``oset`` (with replacement)."""
    rng = np.random.default_rng([int(seed), int(index), 4099])
    return np.asarray(oset.ids, np.int32)[rng.integers(0, len(oset.ids), n_objects)]


def sample_specs(oset, copies, ids: Iterable[int], seed: int, params: piles.PileParams) -> piles.PileSpec:
    """Drop specs of piles ``ids`` with classes drawn with replacement (copy ids, see module doc)."""
    N = params.objects_per_pile
    specs = []
    for i in ids:
        cls = draw_classes(oset, N, seed, i)
        seen: dict[int, int] = {}
        cid = []
        for c in cls:
            cid.append(int(c) + COPY_STRIDE * seen.get(int(c), 0))
            seen[int(c)] = seen.get(int(c), 0) + 1
        sub = copies.subset(cid, name="pile")
        specs.append(piles.sample_pile_specs(sub, 1, seed, params, start=int(i)))
    return piles.PileSpec.concat(specs)


def generate(oset, ids: Iterable[int], seed: int = 0, params: piles.PileParams = DEFAULT_PARAMS,
             render: bool = True, nthread: int | None = None, generator=None, backend: str = "native") -> piles.PileResult:
    """Settle piles ``ids`` and measure them; class ids folded back to ``oset`` ids. ``backend``: a resolved
    implementation (``sim.backends.Impl`` name: "native" | "jax" | "warp"; ``sim.backends.resolve`` maps "auto" /
    "mjx" onto them)."""
    ids = list(ids)
    gen = generator or piles.PileGenerator(copies_set(oset, params.objects_per_pile), params)
    res = gen.run(sample_specs(oset, gen.object_set, ids, seed, params), backend=backend, render=render, nthread=nthread)
    return dataclasses.replace(res, class_ids=(res.class_ids % COPY_STRIDE).astype(np.int32))


def generate_to_folder(out, n: int, set_name: str = "primitives", objects_dir: str | None = None, seed: int = 0,
                       batch: int = 32, params: piles.PileParams = DEFAULT_PARAMS,
                       nthread: int | None = None, backend: str = "mujoco", impl: str = "auto",
                       options: backends.Options = backends.Options(), first: int = 0) -> pathlib.Path:
    """Piles first..n-1 into ``out`` as gen_piles shards (resumable: recorded shards are skipped; CLI:
    ``experiments/gen_safepicking_piles.py``). Shard k always holds ids k*batch..(k+1)*batch-1 (clipped to
    first..n-1), so ``first=9000`` makes the test range alone and a later run from 0 adds the rest. ``backend`` "mujoco" | "mjx" | "auto" and MJX ``impl`` "auto" |
    "jax" | "warp" go through ``sim.backends.resolve``; each shard's record names the implementation it ran on."""
    from sim.piles.rates import GPU_FASTER

    out = pathlib.Path(out)
    oset = object_set(set_name, objects_dir)
    meta = {"kind": "safepicking_piles", "set": set_name, "ids": list(oset.ids), "seed": int(seed), "batch": int(batch),
            "objects_per_pile": params.objects_per_pile, "bin_half_size": list(params.bin.half_size),
            "bin_height": params.bin.height, "speed_threshold": params.speed_threshold,
            "noslip_iterations": params.options.noslip_iterations}
    shards = sio.ShardedOutput(out, meta)
    gen, resolved = None, None
    if not 0 <= first < n:
        raise ValueError(f"first must be in 0..n-1 (the piles made are first..n-1), got first={first}, n={n}")
    for k in range(first // batch, -(-n // batch)):
        key = f"piles_{k:05d}.npz"
        ids = range(max(first, k * batch), min(n, (k + 1) * batch))
        if (shards.items.get(key) or {}).get("count", 0) >= len(ids) and (out / key).exists():
            continue
        resolved = resolved or backends.resolve(backend, impl, gpu_faster=GPU_FASTER)
        gen = gen or piles.PileGenerator(copies_set(oset, params.objects_per_pile), params, options)
        res = generate(oset, ids, seed, params, nthread=nthread, generator=gen, backend=resolved.impl)
        sio.atomic_save_npz(out / key, **res.arrays())
        shards.add(key, {"start": ids.start, "count": len(ids), "stable": int(res.stable.sum()),
                         "backend": backends.Impl(resolved.impl).value})
    return out


def load_piles(folder, ids: Iterable[int] | None = None) -> dict[int, Pile]:
    """{pile id: Pile} from a folder of pile shards (gen_piles layout); ``ids`` None = all."""
    d = pathlib.Path(folder)
    files = sorted(d.glob("piles_*.npz")) if d.is_dir() else []
    if not files:
        raise FileNotFoundError(
            f"no pile shards (piles_*.npz) in {str(d)!r}: the folder is missing or empty. Generate the SafePicking "
            "piles first with skills.safepicking.piles.generate_to_folder(out, n) (or experiments.gen_piles with "
            "objects_per_pile=8 for distinct-class piles) and pass that folder.")
    want = None if ids is None else {int(i) for i in ids}
    out: dict[int, Pile] = {}
    for f in files:
        with np.load(f) as z:
            idx = z["index"]
            rows = np.arange(len(idx)) if want is None else np.flatnonzero(np.isin(idx, list(want)))
            for r in rows:
                out[int(idx[r])] = Pile(int(idx[r]), z["class_ids"][r].astype(np.int32), z["quat"][r].astype(np.float64),
                                        z["pos"][r].astype(np.float64), z["visibility"][r].astype(np.float32),
                                        bool(z["stable"][r]))  # same fields as from_result
    if want is not None:
        missing = sorted(want - set(out))
        if missing:
            have = sorted(out) or "none"
            raise KeyError(
                f"piles {missing[:10]}{' ...' if len(missing) > 10 else ''} are not in {str(d)!r} (found of the "
                f"requested: {have if len(str(have)) < 200 else str(have)[:200]}); generate them with "
                f"generate_to_folder(out, n) using n > {max(missing)}, or ask for ids that exist.")
    return out


def from_result(res: piles.PileResult) -> dict[int, Pile]:
    """{pile id: Pile} of a PileResult (e.g. from :func:`generate`)."""
    return {int(res.index[b]): Pile(int(res.index[b]), np.asarray(res.class_ids[b], np.int32),
                                    np.asarray(res.quat[b], np.float64), np.asarray(res.pos[b], np.float64),
                                    np.asarray(res.visibility[b], np.float32), bool(res.stable[b]))
            for b in range(len(res.index))}


def manifest(folder) -> dict:
    """The folder's manifest.json (meta + shards)."""
    return json.loads((pathlib.Path(folder) / "manifest.json").read_text())
