"""The reorientation's shared waypoint IKs (skills.reorientbot.reorient_ik): the place accepted within the design's
5 cm / 1 deg, recomputed by forward kinematics on targets walking out of the arm's reach, and the held object's
table penetration against the analytic depth of a box lowered into the table."""

import numpy as np
import pytest

import jax
from skills import kinematics as kin
from skills import planning as pl
from skills.reorientbot import reorient_ik as rik
from skills.reorientbot import shelf
from skills.reorientbot import tasks as tk
from skills.safepicking import piles as sp


def _down(x):
    """(4, 4) tip pose at (x, 0, 0.3) pointing straight down."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [x, 0.0, 0.3]
    return T


def test_place_accepts_the_design_tolerance():
    kp = kin.make_params("i", range_fraction=pl.PLANNING_RANGE_FRACTION)
    xs = np.linspace(0.5, 1.12, 32)  # 2 cm steps, from well inside the reach to far beyond it
    T = np.stack([_down(x) for x in xs])
    q, ok, exact = rik.place(kp, T, np.zeros(7), jax.random.PRNGKey(0), batch=len(xs))
    Ta = np.asarray(kin.tip_pose(kp, q.astype(np.float32)), np.float64)
    err = np.linalg.norm(Ta[:, :3, 3] - T[:, :3, 3], axis=1)
    ang = np.arccos(np.clip((np.einsum("nij,nij->n", Ta[:, :3, :3], T[:, :3, :3]) - 1) / 2, -1, 1))
    assert np.all(~exact | ((err <= 1.1e-3) & (ang <= rik.PLACE_ROT_TOLERANCE + 1e-3))) and np.all(ok | ~exact)
    assert np.all(~ok | ((err <= rik.PLACE_TOLERANCE + 1e-4) & (ang <= rik.PLACE_ROT_TOLERANCE + 1e-3)))
    assert np.all(ok | (err > rik.PLACE_TOLERANCE - 1e-3) | (ang > rik.PLACE_ROT_TOLERANCE - 1e-3))
    assert exact[0] and not exact[-1] and (ok & ~exact).any()  # reachable, beyond reach, accepted by the tolerance
    assert not ok[-1]
    # a tighter tolerance accepts fewer
    _, ok_tight, _ = rik.place(kp, T, np.zeros(7), jax.random.PRNGKey(0), tol=0.01, batch=len(xs))
    assert np.all(ok_tight <= ok) and ok_tight.sum() < ok.sum()


@pytest.fixture(scope="module")
def task_scene(tmp_path_factory):
    oset = sp.object_set("primitives")
    d = tmp_path_factory.mktemp("rik") / "piles"
    sp.generate_to_folder(d, 2, batch=2)
    tp = tk.TaskParams()
    task = next(t for t in (tk.make_task(s, sp.load_piles(d), oset, tp) for s in range(8)) if t.status == 0)
    return tk.TaskScene(task, oset, tp), shelf.object_vertices(oset.by_id(task.class_id)), tp


@pytest.mark.parametrize("depth", [-0.001, 0.01, 0.03])
def test_table_penetration_of_a_lowered_object(task_scene, depth):
    """The target held level (object frame = world axes) at (0.5, -0.45) with its lowest hull vertex ``depth`` below
    the table top: the penetration is that depth (MuJoCo contact with the table), zero when it hangs 1 mm above."""
    scene, verts, tp = task_scene
    q = np.array([0.0, 0.3, 0.0, -1.8, 0.0, 2.1, 0.785])
    T_tip = np.asarray(kin.tip_pose(kin.make_params(tp.tool), q.astype(np.float32)), np.float64)
    T_obj = np.eye(4)
    T_obj[:3, 3] = [0.5, -0.45, tp.table_z - depth - verts[:, 2].min()]
    att = pl.Attachment(scene.target_body, np.linalg.inv(T_tip) @ T_obj)
    assert rik.table_penetration(scene.checker, q, att) == pytest.approx(max(depth, 0.0), abs=1.5e-3)
