"""What every drop backend shares: input checks, lowest-vertex heights and the :class:`DropResult` assembly."""

from __future__ import annotations

import numpy as np

from sim.drops.config import DropResult
from sim.drops.model import DropScene


def _check_inputs(scene: DropScene, class_ids, quat, pos):
    cidx = scene.class_index(class_ids)
    b = len(cidx)
    if b == 0:
        raise ValueError("empty batch: class_ids has no drops")
    quat = np.asarray(quat, dtype=np.float64)
    pos = np.asarray(pos, dtype=np.float64)
    if quat.shape != (b, 4):
        raise ValueError(f"quat must have shape (B, 4) = ({b}, 4) (wxyz), got {quat.shape}")
    if pos.shape != (b, 3):
        raise ValueError(f"pos must have shape (B, 3) = ({b}, 3) (m), got {pos.shape}")
    if not (np.all(np.isfinite(quat)) and np.all(np.isfinite(pos))):
        bad = np.flatnonzero(~(np.isfinite(quat).all(1) & np.isfinite(pos).all(1)))
        raise ValueError(f"release pose is NaN/inf for drops {bad[:10].tolist()}")
    norm = np.linalg.norm(quat, axis=1)
    if np.any(np.abs(norm - 1) > 1e-3):
        bad = np.flatnonzero(np.abs(norm - 1) > 1e-3)
        raise ValueError(f"release quaternions must be unit (wxyz); drops {bad[:10].tolist()} have norms {norm[bad[:10]]}")
    quat = quat / norm[:, None]
    low = min_vertex_height(scene, cidx, quat, pos) - scene.config.table_z
    if np.any(low < -1e-4):
        bad = np.flatnonzero(low < -1e-4)
        raise ValueError(
            f"release pose penetrates the table for drops {bad[:10].tolist()} (lowest vertex {low[bad[:10]]} m "
            f"below z={scene.config.table_z}); release above the table"
        )
    return cidx, quat, pos


def min_vertex_height(scene: DropScene, cidx: np.ndarray, quat: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """World z (m) of the lowest hull vertex of each drop; cidx (B,) table rows, quat (B,4) wxyz, pos (B,3)."""
    quat = np.asarray(quat, np.float64)
    if quat.ndim != 2 or quat.shape[1] != 4:
        raise ValueError(f"quat must have shape (B, 4), got {quat.shape}")
    cidx = np.asarray(cidx)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    w, x, y, z = q.T
    r3 = np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], 1)  # third row of R (B,3)
    low = np.full(len(cidx), np.nan)
    for c in np.unique(cidx):  # one small matmul per class
        rows = cidx == c
        r, v = r3[rows], scene.hull_verts[c]  # broadcasting, not BLAS: small, and BLAS threads contend
        low[rows] = (r[:, 0:1] * v[:, 0] + r[:, 1:2] * v[:, 1] + r[:, 2:3] * v[:, 2]).min(1)
    return low + np.asarray(pos, np.float64)[:, 2]


def _result(scene, cidx, qpos, settled, t_settle, lin, ang, finite, sim_time) -> DropResult:
    quat = qpos[:, 3:7]
    n = np.linalg.norm(quat, axis=1, keepdims=True)
    quat = np.where(np.isfinite(n) & (n > 0), quat / np.where(n > 0, n, 1), np.nan)
    low = min_vertex_height(scene, cidx, quat, qpos[:, :3])
    pen = np.where(finite, np.maximum(0.0, scene.config.table_z - low), np.nan)
    return DropResult(
        class_id=np.asarray(scene.class_ids, np.int64)[cidx],
        quat=quat,
        pos=qpos[:, :3].copy(),
        settled=np.asarray(settled, bool) & np.asarray(finite, bool),
        settle_time=np.asarray(t_settle, np.float64),
        lin_speed=np.asarray(lin, np.float64),
        ang_speed=np.asarray(ang, np.float64),
        penetration=pen,
        finite=np.asarray(finite, bool),
        sim_time=np.asarray(sim_time, np.float64),
    )
