"""ReorientBot planners: the ADD-S AUC success criterion (analytic cases), the heuristic's reorientation poses on a
real task scene (spot, resting height, grasp-normal rule recomputed), and experiments.eval_reorientbot end to end at
tiny size (per-task JSON, summary and paired differences recomputed from them, the side-by-side GIF, resume skips
finished tasks, workers=2 writes the serial run's files and seeded record fields (task, candidate counts),
one-paragraph errors)."""

import json
import shutil

import numpy as np
import pytest

from experiments import eval_reorientbot as ev
from sim import robot as rb
from skills.reorientbot import candidates as C
from skills.reorientbot import grasps as gr
from skills.reorientbot import planner as P
from skills.reorientbot import shelf
from skills.reorientbot import tasks as tk
from skills.safepicking import piles as sp
from tests.experiments.test_harness import run_script


def test_adds_auc_analytic():
    pose = np.array([0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0])
    pts = np.random.default_rng(0).normal(size=(50, 3)) * 0.01
    assert P.adds_auc(pts, pose, pose) == 1.0
    far = pose + np.array([0.3, 0, 0, 0, 0, 0, 0])
    assert P.adds_auc(pts, pose, far) == 0.0
    # one point shifted 5 cm: the fraction of the 50 thresholds in [0, 0.1] above 0.05
    one = np.zeros((1, 3))
    shifted = pose + np.array([0, 0.05, 0, 0, 0, 0, 0])
    assert P.adds_auc(one, pose, shifted) == pytest.approx(np.mean(np.linspace(0, 0.1, 50) >= 0.05))
    # symmetric: a ring of points turned by one step about its axis matches itself (nearest neighbour, not ADD)
    a = np.linspace(0, 2 * np.pi, 36, endpoint=False)
    ring = np.stack([0.05 * np.cos(a), 0.05 * np.sin(a), np.zeros_like(a)], 1)
    turn = np.array([0.1, 0.2, 0.3, np.cos(np.pi / 36), 0, 0, np.sin(np.pi / 36)])
    assert P.adds_auc(ring, pose, turn) >= 1.0 - 1 / 50  # only the 0 threshold may miss (round-off)


def _task_scene(piles, seed, tp=tk.TaskParams()):
    task = tk.make_task(seed, sp.load_piles(piles), sp.object_set("primitives"), tp)
    assert task.status == 0
    return task, P.ReorientScene(task, sp.object_set("primitives"), tp, seed=seed)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    d = tmp_path_factory.mktemp("reorient_plan")
    sp.generate_to_folder(d / "piles", 2, batch=2)
    return d


def test_execution_blocked_arm_and_limit_overshoot(work):
    """A planned motion whose start the arm is not at (held back by contact) raises Blocked with the deviation,
    before any physics step; within START_TOL it runs. A waypoint within LIMIT_SLACK past a joint limit is clipped,
    one further out is refused."""
    task, scene = _task_scene(work / "piles", next(s for s in range(8) if tk.make_task(
        s, sp.load_piles(work / "piles"), sp.object_set("primitives"), tk.TaskParams()).status == 0))
    q = scene.exec.q()
    t0 = scene.data.time
    far = np.stack([q + 0.3, q + 0.4])
    plan = {"free_path": far, "q_grasp": q, "q_press": q, "q_post": q, "transport": far, "q_preplace": q}
    with pytest.raises(P.Blocked, match=r"0\.300 rad from the start"):
        P.execute_reorient(scene, plan, P.PlannerParams())
    assert scene.data.time == t0
    res = P._run(scene, np.stack([q + 0.5 * P.START_TOL, q]), 1.0)
    assert res.duration > 0 and np.abs(scene.exec.q() - q).max() < 0.02
    # a waypoint a few mrad past a joint limit (the soft limits let the physics overshoot) is clipped, not refused
    edge = q.copy()
    edge[4] = rb.JOINT_UPPER[4] + 0.5 * P.LIMIT_SLACK
    path = np.stack([q, edge])
    P._run(scene, path, 1.0)
    assert scene.exec.q()[4] == pytest.approx(rb.JOINT_UPPER[4], abs=0.02)
    edge[4] = rb.JOINT_UPPER[4] + 2 * P.LIMIT_SLACK  # beyond the slack: a planning error, refused
    with pytest.raises(ValueError, match="violates its limits"):
        P._run(scene, np.stack([scene.exec.q(), edge]), 1.0)


def test_heuristic_poses_rest_at_the_spot_with_the_normal_rule(work):
    piles = sp.load_piles(work / "piles")
    oset = sp.object_set("primitives")
    tp = tk.TaskParams()
    task = next(t for t in (tk.make_task(s, piles, oset, tp) for s in range(8)) if t.status == 0)
    scene = P.ReorientScene(task, oset, tp)
    p = P.PlannerParams()
    verts = shelf.object_vertices(scene.obj)
    kept_any = False
    for n_obj in (np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0])):
        poses, tried = C.heuristic_poses(scene, n_obj, p)
        assert tried == 16 and len(poses) <= 16
        for pose in poses:
            T = gr.pose_matrix(pose)
            assert np.allclose(pose[:2], p.heuristic_spot)
            low = (verts @ T[:3, :3].T + T[:3, 3])[:, 2].min()
            assert low == pytest.approx(tp.table_z + 0.001, abs=1e-4)  # resting 1 mm above the table
            n = T[:3, :3] @ n_obj
            assert -n[0] / np.linalg.norm(n[:2]) >= np.cos(np.pi / 4) - 1e-9
            kept_any = True
    assert kept_any


# record fields compared between runs: the task's and the candidate sampling's counts (seeded per task); not the
# timings, nor anything downstream of OMPL's paths (unseeded RRT-Connect with time limits: the plan found, the
# outcome flags, poses, lengths and times may differ between any two runs)
SEEDED = ("seed", "method", "tool", "class_id", "thesis_id", "face")
SAMPLED = ("n_pile_grasps", "n_goal_grasps", "n_poses", "n_selected")


def test_eval_cli_end_to_end_resume_and_errors(work):
    out = work / "ev"
    args = [f"out={out}", f"piles={work / 'piles'}", "tools=[i]", "scorers_i=null", "n_tasks=2", "max_seeds=8",
            "max_plans=4", "n_resamples=50", "gif_tasks=1", "gif_size=[48,36]", "gif_frames=3",
            f"compile_cache={work / 'jax_cache'}"]  # the workers below load the programs compiled here
    s = ev.main(args)
    tasks = json.loads((out / "tasks_i.json").read_text())
    assert len(tasks["seeds"]) == 2 and tasks["scanned"] == 2 + sum(tasks["rejected"].values())
    recs = {}
    for m in ("learned", "heuristic"):
        files = sorted((out / "i" / m).glob("*.json"))
        assert [f.name for f in files] == [f"{seed:06d}.json" for seed in tasks["seeds"]]
        recs[m] = [json.loads(f.read_text()) for f in files]
        for r in recs[m]:
            assert r["success"] == (r["success_reorient"] and r["success_place"]) and r["planning_time"] > 0
            assert r["counts"]["candidates"] <= 4
        got = s["tools"]["i"]["methods"][m]
        assert got["success"]["mean"] == pytest.approx(np.mean([x["success"] for x in recs[m]]))
        assert got["success_reorient"]["mean"] == pytest.approx(np.mean([x["success_reorient"] for x in recs[m]]))
    # the paired differences learned - heuristic, recomputed from the records (both methods ran the same tasks)
    pr = s["tools"]["i"]["paired"]["learned - heuristic"]
    assert pr["tasks"] == 2 and pr["n_resamples"] == 50
    for k in ("success", "success_reorient"):
        assert pr["metrics"][k]["difference"] == pytest.approx(np.mean([float(a[k]) - float(b[k]) for a, b in zip(
            recs["learned"], recs["heuristic"])]))
    both = [(a, b) for a, b in zip(recs["learned"], recs["heuristic"]) if a["success"] and b["success"]]
    assert pr["both_solved"] == len(both) == pr["metrics"]["planning_time"]["n"]
    if len(both) < 2:
        assert pr["metrics"]["planning_time"]["lo"] is None
    tables = (out / "tables.md").read_text()
    assert tables.count("| i | learned |") == tables.count("| i | heuristic |") == 1
    assert tables.count("| i | learned - heuristic |") == 5 and "## Paired differences" in tables
    # the first task's GIF: both methods' executed runs side by side, gif_frames frames of 2 x 48 by 36 px
    import imageio.v2 as imageio

    gif = out / "gifs" / f"i_{tasks['seeds'][0]:06d}.gif"
    assert s["gifs"] == [str(gif)]
    frames = imageio.mimread(gif)
    executed = any(r[0]["execution_time"] is not None for r in recs.values())  # else only the start state
    assert len(frames) == (3 if executed else 1) and frames[0].shape[:2] == (36, 96)
    assert all(np.asarray(f)[..., :3].std() > 1 for f in frames)  # rendered scenes, not blank tiles
    # rerun: every task is finished, nothing is rewritten
    mt = {f: f.stat().st_mtime_ns for f in out.glob("i/*/*.json")}
    ev.main(args)
    assert {f: f.stat().st_mtime_ns for f in out.glob("i/*/*.json")} == mt
    # workers=2 (a task per process; the same tasks file): the same files, GIF and seeded fields of every record
    par = work / "ev_workers"
    par.mkdir()
    shutil.copy(out / "tasks_i.json", par / "tasks_i.json")
    s2 = ev.main([*args, f"out={par}", "workers=2"])
    assert sorted(str(f.relative_to(par)) for f in par.rglob("*") if f.is_file()) == sorted(
        str(f.relative_to(out)) for f in out.rglob("*") if f.is_file())
    assert s2["config"]["workers"] == 2 and s2["gifs"] == [str(par / gif.relative_to(out))]
    for m in recs:
        got = [json.loads((par / "i" / m / f"{seed:06d}.json").read_text()) for seed in tasks["seeds"]]
        assert [{k: r[k] for k in SEEDED} for r in got] == [{k: r[k] for k in SEEDED} for r in recs[m]], m
        for r, q in zip(got, recs[m]):
            assert {k: r["counts"].get(k) for k in SAMPLED} == {k: q["counts"].get(k) for k in SAMPLED}, m
            assert r["counts"].get("best_score", 0.0) == pytest.approx(q["counts"].get("best_score", 0.0), rel=1e-5, abs=1e-6)
    with pytest.raises(ValueError, match="workers must be >= 0, got -1"):
        ev.main([*args, "workers=-1"])
    r = run_script("eval_reorientbot", *args, "methods=[magic]", cwd=work)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "magic" in r.stderr
    r = run_script("eval_reorientbot", *args, "tools=[x]", cwd=work)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "unknown suction tool 'x'" in r.stderr


def test_learned_plan_rechecked_and_executed_in_physics(work):
    """Seed 0 of the fixture's piles has a reorientation plan among the (untrained) learned planner's candidates:
    the plan is re-checked independently (forward kinematics at the place configuration, dense path checks) and
    executed in native MuJoCo; the object ends near the planned reorientation pose."""
    import jax

    from skills import planning as pl
    from skills.reorientbot import scorers as sc
    from skills.reorientbot import train as T

    task, scene = _task_scene(work / "piles", 0)
    p = P.PlannerParams(settle=0.5, max_plans=48)
    pose_p = sc.init_params(sc.PoseModel(), jax.random.PRNGKey(0))
    way_p = sc.init_params(sc.WaypointModel(), jax.random.PRNGKey(1))
    hm = T.scene_heightmaps(task.pile_class_ids[None], task.pile_poses[None], sp.object_set("primitives"))[0]
    pts, nrm, poses, info = C.learned_candidates(scene, pose_p, way_p, hm, p, np.random.default_rng([0, 0]))
    assert len(pts) == 48 and info["n_selected"] <= 1000 and np.all(np.isfinite(poses))
    plan, counts = P.plan_reorient(scene, pts, nrm, poses, p)
    if plan is None:
        pytest.skip(f"no reorientation plan found this time ({counts}); RRT-Connect is randomised")
    # forward kinematics: the tip at the place configuration holds the object at the reorientation pose (within
    # the design's place tolerance), at most max_penetration into the table (lowest hull vertex)
    T_tip_g = scene.tip_of(plan["q_grasp"][None])[0]
    T_obj_tip = np.linalg.inv(gr.pose_matrix(scene.init_pose)) @ T_tip_g
    T_obj_place = scene.tip_of(plan["q_place"][None])[0] @ np.linalg.inv(T_obj_tip)
    assert np.linalg.norm(T_obj_place[:3, 3] - plan["reorient_pose"][:3]) < p.place_tolerance + 0.003
    low = np.min(shelf.object_vertices(scene.obj) @ T_obj_place[:3, :3].T + T_obj_place[:3, 3], axis=0)[2]
    assert tk.TaskParams().table_z - low < p.max_penetration + 1e-3
    np.testing.assert_allclose(plan["transport"][0], plan["q_post"], atol=1e-6)
    np.testing.assert_allclose(plan["transport"][-1], plan["q_place"], atol=1e-6)
    assert plan["length"] == pytest.approx(np.sum(np.linalg.norm(np.diff(plan["transport"], axis=0), axis=1)))
    ck = scene.checker()
    att = pl.Attachment(scene.target_body, np.linalg.inv(T_obj_tip))
    assert ck.motion_valid(plan["free_path"], None, (), resolution=0.01)[0]
    assert ck.motion_valid(plan["transport"][:-1], att, (), resolution=0.01)[0]
    ex = P.execute_reorient(scene, plan, p)
    assert ex["held"] and ex["execution_time"] > 0
    settled = np.asarray(ex["settled_pose"])
    assert np.linalg.norm(settled[:2] - plan["reorient_pose"][:2]) < 0.05  # released there, settled on the table


def test_shelf_insertion_follows_the_cartesian_line(work):
    """The insertion paths of plan_place keep the held object on the straight pre-place -> goal line: forward
    kinematics at every waypoint puts the tip on the segment with the goal orientation (the former single
    joint-space segment swung the object into the shelf walls on most goal grasps)."""
    task, scene = _task_scene(work / "piles", 3)
    p = P.PlannerParams()
    gg = gr.goal_grasps(scene.obj, task.goal_pose, task.preplace_pose, np.random.default_rng(0))
    T_wo = gr.pose_matrix(task.goal_pose)
    T_tip = gr.tip_poses(gg.points @ T_wo[:3, :3].T + T_wo[:3, 3], gg.normals @ T_wo[:3, :3].T)
    q_goal, ok = scene.ik(T_tip, rb.Q_HOME, True, p.ik_batch)
    T_goal = scene.tip_of(q_goal)
    out = task.preplace_pose[:3] - task.goal_pose[:3]
    paths, ok_line = P._insertion_paths(scene, T_goal, q_goal, out, p)
    assert paths.shape == (len(gg), p.insertion_steps + 1, 7)
    good = np.flatnonzero(ok & ok_line)
    assert len(good) >= len(gg) // 2
    for s in good:
        # dense joint-space interpolation between the IK'd waypoints stays within 5 mm / 3 deg of the line
        dense = np.concatenate([np.linspace(a, b, 10, endpoint=False) for a, b in zip(paths[s][:-1], paths[s][1:])])
        T = scene.tip_of(np.concatenate([dense, paths[s][-1:]]))
        rel = T[:, :3, 3] - T_goal[s, :3, 3]
        along = rel @ out / (out @ out)
        assert np.all((along > -0.01) & (along < 1.01))
        assert np.linalg.norm(rel - along[:, None] * out, axis=1).max() < 0.005
        cos = np.clip((np.einsum("nij,ij->n", T[:, :3, :3], T_goal[s, :3, :3]) - 1) / 2, -1, 1)
        assert np.degrees(np.arccos(cos)).max() < 3.0
        np.testing.assert_allclose(paths[s][-1], q_goal[s], atol=1e-9)


@pytest.fixture(scope="module")
def piles4(tmp_path_factory):
    d = tmp_path_factory.mktemp("reorient_plan4")
    sp.generate_to_folder(d / "piles", 4, batch=4)
    return d / "piles"


def test_heuristic_solves_a_task_end_to_end(piles4):
    """The heuristic (no training) reorients and places seed 3 of four tiny piles into the shelf slot in native
    MuJoCo; the ADD-S AUC of the final pose is recomputed here by brute-force nearest neighbours."""
    oset = sp.object_set("primitives")
    tp = tk.TaskParams()
    task = tk.make_task(3, sp.load_piles(piles4), oset, tp)
    assert task.status == 0
    r = P.run_task(task, oset, tp, "heuristic", P.PlannerParams(settle=0.5))
    assert r["success_reorient"], r["counts"]
    assert r["place"]["planned"] and r["place"]["held"], r["place"]
    pts = np.asarray(oset.by_id(task.class_id).surface_points, np.float64)
    A, B = gr.pose_matrix(task.goal_pose), gr.pose_matrix(np.asarray(r["final_pose"]))
    pa, pb = pts @ A[:3, :3].T + A[:3, 3], pts @ B[:3, :3].T + B[:3, 3]
    d = np.concatenate([np.sqrt(((c[:, None] - pb[None]) ** 2).sum(-1)).min(1) for c in np.array_split(pa, -(-len(pa) // 256))])
    auc = np.mean([np.mean(d <= t) for t in np.linspace(0, 0.1, 50)])
    assert auc == pytest.approx(r["auc"], abs=1e-6)
    assert auc > 0.9 and r["success"]


def test_learned_scoring_compiles_once_across_tasks(work):
    """The learned planner pads the scorers' inputs to fixed shapes: two tasks with different numbers of valid
    reorientation poses reuse one compiled pose model and one compiled waypoint model; the candidates are valid
    poses of each task, in non-increasing score order of the grasp's top poses."""
    import jax

    from skills.reorientbot import scorers as sc
    from skills.reorientbot import train as T

    oset = sp.object_set("primitives")
    pose_p = sc.init_params(sc.PoseModel(), jax.random.PRNGKey(0))
    way_p = sc.init_params(sc.WaypointModel(), jax.random.PRNGKey(1))
    p = P.PlannerParams(max_plans=8, pose_bucket=40960)  # the fixture's two tasks fall in one bucket of this size
    sizes, n_poses = [], []
    for seed in (3, 7):
        task, scene = _task_scene(work / "piles", seed)
        hm = T.scene_heightmaps(task.pile_class_ids[None], task.pile_poses[None], oset, chunk=1)[0]
        pts, nrm, poses, info = C.learned_candidates(scene, pose_p, way_p, hm, p, np.random.default_rng([seed, 0]))
        sizes.append((sc.score_reorient_poses._cache_size(), sc.score_waypoints._cache_size()))
        n_poses.append(info["n_poses"])
        assert len(pts) == 8 and 0 < info["n_selected"] <= 1000
        assert np.allclose(np.linalg.norm(poses[:, 3:], axis=1), 1.0) and np.all(poses[:, 2] > 0)
        assert scene.timing["scoring"] > 0 and scene.timing["sampling"] > 0
    assert n_poses[0] != n_poses[1] and -(-n_poses[0] // p.pose_bucket) == -(-n_poses[1] // p.pose_bucket)
    assert sizes[0] == sizes[1]  # no new compile for the second task


def _frame(pos, z):
    """(4, 4) tip pose at ``pos`` with its +z along ``z`` (x horizontal)."""
    z = np.asarray(z, np.float64) / np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0], z) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, pos
    return T


def test_post_grasp_lifts_or_retreats_along_the_cup(piles4):
    """The post-grasp: a cup pointing down lifts 20 cm straight up; a horizontal cup low beside an object at the
    reorientation spot (pointing away from the base), whose straight lift has no IK, backs 20 cm out along its axis
    and 2 cm up (the design's fallback, clear of the table); a cup tilted up is never backed out (that would push
    the object into the table). Checked by forward kinematics of the returned configurations."""
    task, scene = _task_scene(piles4, 7)
    p = P.PlannerParams()
    T = np.stack([_frame([0.5, -0.4, 0.25], [0, 0, -1]), _frame([0.471, -0.464, 0.05], [0.71, -0.7, 0.0]),
                  _frame([0.471, -0.464, 0.05], [0.66, -0.66, 0.35])])  # down, horizontal, tilted up
    q_g, ok_g = scene.ik(T, rb.Q_HOME, False, p.ik_batch)
    assert ok_g.all()
    T_g = scene.tip_of(q_g)
    _, _, _, q_post, _, retreat, ok = P._grasp_approach(scene, q_g, p)
    T_post = scene.tip_of(q_post)
    np.testing.assert_array_equal(retreat, [False, True, False])
    assert ok[0] and ok[1]
    up = [0] + [2] * bool(ok[2])  # the tilted cup: lifted straight up if at all
    np.testing.assert_allclose(T_post[up, :3, 3], T_g[up, :3, 3] + [0, 0, p.lift], atol=2e-3)
    back = T_g[1, :3, 3] - p.lift * T_g[1, :3, 2] + [0, 0, p.retreat_clearance]
    np.testing.assert_allclose(T_post[1, :3, 3], back, atol=2e-3)
    for i in [1, *up]:
        np.testing.assert_allclose(T_post[i, :3, :3], T_g[i, :3, :3], atol=0.03)
    # the world-z lift of the horizontal cup really has no IK (so the fallback was needed)
    _, ok_up = scene.ik(P._up(T_g[1:2], p.lift), q_g[1:2], False, p.ik_batch)
    assert not ok_up[0]
