"""ReorientBot's candidate selection (authors' design, section 3 "Inference" and section 5): which (pile grasp,
reorientation pose) pairs the planner tries, and in which order.

Learned (:func:`learned_candidates`): pile grasps from the wrist depth image (``n_pile_grasps``, 32) and goal-side
grasps (``n_goal_grasps``, 32); the pose model scores every valid reorientation candidate (10 x 8 x 512,
pre-checked) x goal grasp in one batched call (``scorers.score_reorient_poses``); ``scorers.select_poses`` keeps
<= 1000 above the first threshold leaving > 100; the waypoint model scores pile grasps x those poses; the top
``top_per_grasp`` (3) poses per grasp (96 candidates) come in score order (product of the three probabilities).
The scorers' inputs keep fixed shapes across tasks (poses padded to a multiple of ``pose_bucket``, every
``select_poses`` slot and ``n_pile_grasps`` pile grasps scored, padding masked), so a long evaluation compiles each
scorer a few times at most.

Heuristic (:func:`heuristic_candidates`, the design's baseline): the goal grasp nearest the centroid of the
goal-visible points; one spot (0.5, -0.5) with the canonical orientation at 16 yaws resting 1 mm above the table; a
pose is kept if the object there collides with nothing and the goal grasp's normal, projected horizontally, is
within 45 deg of -X; up to 3 random pile grasps (of 100) per kept pose.

Both return (grasp points (K, 3) world, normals (K, 3), reorientation poses (K, 7), info) for
``planner.plan_reorient``; ``scene`` is a ``planner.ReorientScene`` and ``p`` its ``planner.PlannerParams``.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import jax
import mujoco
import numpy as np

from sim.padding import pad_rows
from skills.reorientbot import grasps as gr
from skills.reorientbot import reorient_poses as rp
from skills.reorientbot import scorers as sc
from skills.reorientbot import shelf

if TYPE_CHECKING:
    from skills.reorientbot.planner import PlannerParams, ReorientScene


def _grasp_feature(points_obj, normals_obj) -> np.ndarray:
    return np.concatenate([points_obj, points_obj - normals_obj], 1).astype(np.float32)  # tool z = inward normal


def learned_candidates(scene: ReorientScene, pose_params, waypoint_params, heightmap, p: PlannerParams,
                       rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """(grasp points (K, 3) world, normals (K, 3), reorient poses (K, 7), info) in planning order (module doc)."""
    from skills.reorientbot import labels as lb

    task = scene.task
    with scene.timed("sampling"):
        depth, mask, K, T_wc = scene.wrist_depth()
        pg = gr.pile_grasps(depth, mask, K, T_wc, rng, gr.GraspParams(n_max=p.n_pile_grasps), class_id=task.thesis_id)
        gg = gr.goal_grasps(scene.obj, task.goal_pose, task.preplace_pose, rng,
                            dataclasses.replace(gr.GOAL_PARAMS, n_max=p.n_goal_grasps))
        poses = lb.reorient_candidates(task, scene.oset, scene.params, p.max_poses or 10**9, rng)
    info = {"n_pile_grasps": len(pg), "n_goal_grasps": len(gg), "n_poses": len(poses)}
    if len(pg) == 0 or len(gg) == 0 or len(poses) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 7)), info
    with scene.timed("scoring"):
        return _learned_order(scene, pose_params, waypoint_params, heightmap, p, rng, pg, gg, poses, info)


def _learned_order(scene, pose_params, waypoint_params, heightmap, p, rng, pg, gg, poses, info):
    """learned_candidates after sampling: both scorers, pose selection, top poses per grasp, planning order.

    The scorers' inputs have fixed shapes across tasks (one compile each): the poses padded to a multiple of
    ``pose_bucket`` (padding never selected), the waypoint model on every slot of ``select_poses`` (padding slots
    scored -inf) and the pile grasps padded to ``n_pile_grasps`` (padding rows dropped)."""
    task = scene.task
    onehot = sc.class_one_hot(task.thesis_id)
    init = np.asarray(scene.init_pose, np.float32)
    n = len(poses)
    padded = pad_rows(poses, -(-n // p.pose_bucket) * p.pose_bucket, np.float32)
    s_pose = sc.score_reorient_poses(pose_params, heightmap, onehot, init, _grasp_feature(gg.points, gg.normals),
                                     padded)
    idx, ok = sc.select_poses(s_pose, jax.random.PRNGKey(int(rng.integers(2**31))), valid=np.arange(len(padded)) < n)
    idx, ok = np.asarray(idx), np.asarray(ok)
    Tinv = np.linalg.inv(gr.pose_matrix(scene.init_pose))
    gp_o = pg.points @ Tinv[:3, :3].T + Tinv[:3, 3]
    gn_o = pg.normals @ Tinv[:3, :3].T
    G = len(pg)
    score, _, _ = sc.score_waypoints(waypoint_params, heightmap, onehot, init,
                                     pad_rows(_grasp_feature(gp_o, gn_o), p.n_pile_grasps, np.float32), padded[idx])
    score = np.where(ok[None], np.asarray(score)[:G], -np.inf)  # (G, slots)
    k = min(p.top_per_grasp, int(ok.sum()))
    top = np.argsort(-score, axis=1)[:, :k]  # (G, k)
    gi = np.repeat(np.arange(G), k)
    pi = top.reshape(-1)
    s = score[gi, pi]
    order = np.argsort(-s, kind="stable")[: p.max_plans]
    info.update(n_selected=int(ok.sum()), best_score=float(s.max()) if len(s) else 0.0)
    return pg.points[gi[order]], pg.normals[gi[order]], poses[idx[pi[order]]], info


def heuristic_goal_grasp(gg: gr.GraspSet) -> tuple[np.ndarray, np.ndarray]:
    """The goal-visible point nearest the centroid of them all and its outward normal (object frame)."""
    i = int(np.argmin(np.linalg.norm(gg.points - gg.points.mean(0), axis=1)))
    return gg.points[i], gg.normals[i]


def heuristic_poses(scene: ReorientScene, normal_obj: np.ndarray, p: PlannerParams) -> tuple[np.ndarray, int]:
    """(kept poses (M, 7), tried): the design's one spot x ``heuristic_yaws`` upright yaws, collision-free, with the
    goal-grasp normal within 45 deg of -X (horizontal projection)."""
    verts = shelf.object_vertices(scene.obj)
    q0 = shelf.canonical_quaternion(scene.obj.class_id, verts)
    out = []
    m = scene.model
    d = mujoco.MjData(m)
    d.qpos[:] = scene.data.qpos
    for k in range(p.heuristic_yaws):
        a = 2 * np.pi * k / p.heuristic_yaws
        qz = np.array([np.cos(a / 2), 0, 0, np.sin(a / 2)])
        q = np.empty(4)
        mujoco.mju_mulQuat(q, qz, np.asarray(q0, np.float64))
        z = float(rp.rest_heights(verts.astype(np.float32), q[None].astype(np.float32), scene.params.table_z)[0])
        pose = np.array([*p.heuristic_spot, z + 0.001, *q])
        n = gr.pose_matrix(pose)[:3, :3] @ normal_obj
        h = n[:2] / max(np.linalg.norm(n[:2]), 1e-9)
        if np.linalg.norm(n[:2]) < 1e-6 or h @ np.array([-1.0, 0.0]) < np.cos(np.pi / 4):
            continue
        d.qpos[scene.target_adr : scene.target_adr + 7] = pose
        mujoco.mj_forward(m, d)
        hit = any(scene.target_body in (m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]) and c.dist < 0
                  for c in d.contact[: d.ncon])
        if not hit:
            out.append(pose)
    return np.array(out).reshape(-1, 7), p.heuristic_yaws


def heuristic_candidates(scene: ReorientScene, p: PlannerParams, rng: np.random.Generator):
    """(grasp points, normals, poses, info) of the heuristic in planning order (module doc)."""
    task = scene.task
    with scene.timed("sampling"):
        depth, mask, K, T_wc = scene.wrist_depth()
        pg = gr.pile_grasps(depth, mask, K, T_wc, rng, gr.GraspParams(n_max=100), class_id=task.thesis_id)
        gg = gr.goal_grasps(scene.obj, task.goal_pose, task.preplace_pose, rng,
                            dataclasses.replace(gr.GOAL_PARAMS, n_max=p.place_grasps))
    info = {"n_pile_grasps": len(pg), "n_goal_grasps": len(gg)}
    if len(pg) == 0 or len(gg) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 7)), info
    _, n_obj = heuristic_goal_grasp(gg)
    with scene.timed("sampling"):
        poses, _ = heuristic_poses(scene, n_obj, p)
    info["n_poses"] = len(poses)
    P, N, R = [], [], []
    for pose in poses:
        j = rng.choice(len(pg), min(p.heuristic_grasps_per_pose, len(pg)), replace=False)
        P.append(pg.points[j]), N.append(pg.normals[j]), R.append(np.repeat(pose[None], len(j), 0))
    if not P:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 7)), info
    m = p.max_plans
    return np.concatenate(P)[:m], np.concatenate(N)[:m], np.concatenate(R)[:m], info
