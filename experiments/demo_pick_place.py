"""Pick-and-place demo: ``python -m experiments.demo_pick_place key=value ...`` (configs/demo_pick_place.yaml).

For each seeded pile (``seed``, ``seed+1``, ... ``n_piles`` of them): a pile of the embedded primitives is
settled (``sim.piles``, native MuJoCo) in front of the Panda; the target (``target`` class name, or ``auto``
= the object with the most objects resting on / above it) is occluded by others. Using the object poses
(ground truth standing in for the map), the objects resting on or blocking the target are moved one by one
(highest first) to the side container (overflow: a low spare tray) with planned collision-free motions (OMPL RRT-Connect + MuJoCo
checks), then the target is picked and placed in the box. Success = the target ends inside the box.

Outputs in ``out``:
* ``pile_{seed}/video.gif``: the run rendered from a fixed camera; ``pile_{seed}/key_{k:02d}_{step}.png``
  key frames after each pick / place; ``pile_{seed}/log.json`` (steps, planning times, success).
* ``summary.json``: per-pile success, counts, planning-time stats (median, p90), wall times.
"""

from __future__ import annotations

import pathlib
import time

import imageio.v2 as imageio
import mujoco
import numpy as np
from tqdm import tqdm

from experiments import harness
from sim import io as sio
from sim import objects as sobj
from sim import piles
from skills import pick_place as pp


class FrameRecorder:
    """Physics-step callback that renders the scene from a fixed camera every 1/fps s of sim time."""

    def __init__(self, model, width: int, height: int, fps: float, enabled: bool = True):
        self.renderer = mujoco.Renderer(model, height, width)
        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.cam.lookat[:] = (0.35, 0.0, 0.15)
        self.cam.distance = 1.9
        self.cam.azimuth = 200.0
        self.cam.elevation = -35.0
        self.period = 1.0 / fps
        self.next_t = 0.0
        self.frames: list[np.ndarray] = []
        self.enabled = enabled

    def render(self, data) -> np.ndarray:
        self.renderer.update_scene(data, camera=self.cam)
        return self.renderer.render().copy()

    def __call__(self, model, data) -> None:
        if self.enabled and data.time >= self.next_t:
            self.frames.append(self.render(data))
            self.next_t = data.time + self.period

    def close(self):
        self.renderer.close()


def make_pile(object_set, cfg, seed: int):
    params = piles.PileParams(objects_per_pile=cfg.n_objects)
    res = piles.generate_piles(object_set, n=1, seed=seed, params=params, backend="mujoco", render=False, nthread=1)
    pos = res.pos[0] + np.array([cfg.pile_x, cfg.pile_y, 0.0])
    classes = [object_set.by_id(int(c)) for c in res.class_ids[0]]
    return classes, res.quat[0], pos


def choose_target(wc: pp.Workcell, cfg, classes) -> int:
    active = list(range(len(classes)))
    if cfg.target != "auto":
        names = [c.name for c in classes]
        if cfg.target not in names:
            raise ValueError(f"target {cfg.target!r} is not in this pile; pile classes: {names}")
        return names.index(cfg.target)
    counts = [len(pp.blocking_objects(wc.model, wc.data, wc.info, wc.object_set, s, active)) for s in active]
    return int(np.argmax(counts))


def run_pile(object_set, cfg, seed: int, out: pathlib.Path) -> dict:
    t0 = time.perf_counter()
    classes, quat, pos = make_pile(object_set, cfg, seed)
    side = pp.Container("side", (cfg.side_x, cfg.side_y), half_size=tuple(cfg.side_half_size))
    box = pp.Container("box", (cfg.box_x, cfg.box_y), half_size=tuple(cfg.box_half_size), rgba=(0.75, 0.45, 0.3, 1.0))
    spare = pp.Container("spare", (cfg.spare_x, cfg.spare_y), half_size=tuple(cfg.spare_half_size), height=0.03,
                         rgba=(0.5, 0.6, 0.5, 1.0))  # low tray: overflow for blockers when the side container is full
    skill = pp.SkillConfig(plan_timeout=cfg.plan_timeout, speed=cfg.speed, n_candidates=cfg.n_candidates,
                           grasp=cfg.grasp)
    wc = pp.Workcell(classes, quat, pos, [side, box, spare], object_set, tool=cfg.tool, cfg=skill, seed=seed)
    rec = FrameRecorder(wc.model, cfg.width, cfg.height, cfg.fps, enabled=cfg.video)
    wc.callbacks.append(rec)
    wc.step(0.3)  # let the pile settle under the new timestep
    target = choose_target(wc, cfg, classes)
    active = list(range(len(classes)))
    keys = []

    def key_frame(tag):
        img = rec.render(wc.data)
        name = f"key_{len(keys):02d}_{tag}.png"
        sio.atomic_write_bytes(out / name, imageio_png(img))
        keys.append(name)

    key_frame("start")
    moved, failed = [], []
    for _ in range(cfg.max_blocker_moves):
        blockers = [s for s in pp.blocking_objects(wc.model, wc.data, wc.info, object_set, target, active) if s not in failed]
        if not blockers:
            break
        s = blockers[0]
        if wc.pick(s):
            key_frame(f"picked_{s}")
            for name in ("side", "spare"):  # never the target's box
                if wc.suction.attached >= 0:
                    wc.place_in(name)
            if wc.suction.attached >= 0:
                wc.release_here()
            moved.append(s)
            active.remove(s)
            key_frame(f"placed_{s}")
        else:
            failed.append(s)
    remaining = pp.blocking_objects(wc.model, wc.data, wc.info, object_set, target, active)
    success = False
    if wc.pick(target):
        key_frame("picked_target")
        success = wc.place_in("box")
        if wc.suction.attached >= 0:
            wc.release_here()
        key_frame("placed_target")
    wc.go_home()
    key_frame("end")
    if cfg.video and rec.frames:
        frames = rec.frames[:: max(1, int(np.ceil(len(rec.frames) / cfg.max_frames)))]
        import io as _io

        buf = _io.BytesIO()
        imageio.mimsave(buf, frames, format="GIF", duration=1.0 / cfg.fps, loop=0)
        sio.atomic_write_bytes(out / "video.gif", buf.getvalue())
    rec.close()
    plan_times = [e["planning_time"] for e in wc.log if "planning_time" in e and e.get("planned")]
    result = {
        "seed": seed,
        "classes": [c.name for c in classes],
        "target": classes[target].name,
        "target_slot": target,
        "blockers_moved": [classes[s].name for s in moved],
        "blockers_failed": [classes[s].name for s in failed],
        "blockers_remaining_at_target_pick": [classes[s].name for s in remaining],
        "blockers_placed": {c: sum(1 for e in wc.log if e["kind"] == "place" and e.get("container") == c and e.get("success"))
                            for c in ("side", "spare")},
        "released_outside": [classes[e["slot"]].name for e in wc.log if e["kind"] == "release_here"],
        "disturbed_objects": [e["moved_objects"] for e in wc.log if e.get("moved_objects")],
        "success": bool(success),
        "planning_times": plan_times,
        "n_plans": len(plan_times),
        "n_plan_failures": sum(1 for e in wc.log if "planning_time" in e and not e.get("planned")),
        "sim_time": float(wc.data.time),
        "wall_time": time.perf_counter() - t0,
        "key_frames": keys,
        "steps": wc.log,
    }
    sio.atomic_write_json(out / "log.json", result)
    return result


def imageio_png(img: np.ndarray) -> bytes:
    import io as _io

    buf = _io.BytesIO()
    imageio.imwrite(buf, img, format="PNG")
    return buf.getvalue()


def main(argv=None):
    """``python -m experiments.demo_pick_place key=value ...`` (``argv``: a list raises instead of exiting)."""
    return harness.main("demo_pick_place", run, argv)


def run(cfg):
    out = pathlib.Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    object_set = sobj.load_object_set(cfg.objects)
    results = []
    for i in sio.progress(range(cfg.n_piles), desc="piles"):
        seed = cfg.seed + i
        r = run_pile(object_set, cfg, seed, out / f"pile_{seed}")
        results.append(r)
        tqdm.write(f"pile {seed}: target {r['target']}, moved {r['blockers_moved']}, success={r['success']}, "
                   f"{r['wall_time']:.1f} s")
    pt = np.array([t for r in results for t in r["planning_times"]])
    summary = {
        "config": cfg.to_dict(),
        "n_piles": len(results),
        "n_success": int(sum(r["success"] for r in results)),
        "success": [r["success"] for r in results],
        "targets": [r["target"] for r in results],
        "blockers_moved": [len(r["blockers_moved"]) for r in results],
        "planning_time_median_s": float(np.median(pt)) if len(pt) else None,
        "planning_time_p90_s": float(np.percentile(pt, 90)) if len(pt) else None,
        "n_plans": int(len(pt)),
        "wall_time_s": [r["wall_time"] for r in results],
        "hardware": {"simulation": "native MuJoCo (CPU)", **harness.hardware()},
    }
    sio.atomic_write_json(out / "summary.json", summary)
    print(f"success {summary['n_success']}/{summary['n_piles']}; planning time median "
          f"{harness.fmt(summary['planning_time_median_s'])} s, p90 {harness.fmt(summary['planning_time_p90_s'])} s "
          f"over {len(pt)} plans")
    return summary


if __name__ == "__main__":
    main()
