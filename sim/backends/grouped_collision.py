"""Grouped MJX-JAX collision: candidate geom pairs grouped by padded mesh shape instead of by mesh pair.

MJX's collision driver (mujoco/mjx/_src/collision_driver.py, 3.17) groups candidate geom pairs by
FunctionKey(geom types, geom *data ids*, condim): every distinct (mesh, mesh) pair is its own vmapped
collision function, because the convex routines need static vertex / face / edge counts. A pile of 8
convex objects has 28 distinct object-object mesh pairs + 8 plane-mesh + 8 box-mesh = 45 functions; a
multi-hull set hundreds, each traced and compiled separately. :class:`GroupedCollision` groups pairs by
*padded shape* instead: every mesh is padded to the shape of its bucket (vertices: repeat vertex 0; faces:
repeat face 0; face polygons: repeat their last vertex, as MJX itself does; edges: repeat edge 0 -- support
functions, SAT axes and the plane manifold are unchanged by duplicates, which argmax/argmin never pick
before the original), and the per-pair mesh data are gathered into (P, ...) tables, so one vmapped function
serves all pairs of a bucket pair. It also drops pairs between two bodies without degrees of freedom (floor vs
bin walls: their rows have a zero Jacobian) and applies ``max_geom_pairs`` (bounding-sphere top-k per group,
as MJX does per group) and ``max_contact_points`` (deepest contacts per condim) on the new, larger groups.
:func:`patched_collision` replaces ``collision_driver.collision`` only while a program is traced (and
``make_condim`` while its Data is allocated), so other MJX users in the process are unaffected.
"""

from __future__ import annotations

import contextlib

import mujoco
import numpy as np

from sim.backends.options import PAD_MODES
from sim.padding import pad_rows

_VERT_BUCKETS = (8, 16, 32, 64, 128, 256)
_EDGE_BUCKETS = (12, 24, 48, 96, 192, 384, 768)


def _pad_convex(c: dict, sig: tuple[int, int, int, int]) -> dict:
    nv, nf, nfv, ne = sig
    face = np.asarray(c["face"])
    if face.shape[1] < nfv:  # polygon vertices: repeat the last one (MJX's own 'edge' padding)
        face = np.pad(face, ((0, 0), (0, nfv - face.shape[1]), (0, 0)), mode="edge")
    return {
        "vert": pad_rows(c["vert"], nv),
        "face": pad_rows(face, nf),
        "face_normal": pad_rows(c["face_normal"], nf),
        "edge": pad_rows(c["edge"], ne),
        "edge_face_normal": pad_rows(c["edge_face_normal"], ne),
    }


def _shape(c: dict) -> tuple[int, int, int, int]:
    return (int(c["vert"].shape[0]), int(c["face"].shape[0]), int(c["face"].shape[1]), int(c["edge"].shape[0]))


class GroupedCollision:
    """Static collision plan of one model + the traced collision function (see the module docstring)."""

    def __init__(self, m: mujoco.MjModel, mx, pad: str = "bucket"):
        from mujoco.mjx._src import collision_driver as cd

        if pad not in PAD_MODES:
            raise ValueError(f"mjx_pad={pad!r} unknown; valid: {PAD_MODES}")
        G = mujoco.mjtGeom
        self.pad = pad
        self.max_geom_pairs = cd._numeric(m, "max_geom_pairs")
        self.max_contact_points = cd._numeric(m, "max_contact_points")
        # convex data of each mesh (as MJX computes it in put_model) and its padded signature
        conv = {}
        for i, cm in enumerate(mx._impl.mesh_convex):
            if cm is not None:
                conv[i] = {k: np.asarray(getattr(cm, k)) for k in ("vert", "face", "face_normal", "edge", "edge_face_normal")}
        shapes = {i: _shape(c) for i, c in conv.items()}
        if pad == "exact":
            sig = dict(shapes)
        elif pad == "max":
            top = tuple(int(max(s[k] for s in shapes.values())) for k in range(4)) if shapes else (0, 0, 0, 0)
            sig = {i: top for i in shapes}
        else:
            dim, edges = (3, _EDGE_BUCKETS) if pad == "ebucket" else (0, _VERT_BUCKETS)
            bucket = {i: next((b for b in edges if b >= s[dim]), s[dim]) for i, s in shapes.items()}
            top = {}
            for i, s in shapes.items():
                t = top.get(bucket[i], (0, 0, 0, 0))
                top[bucket[i]] = tuple(max(a, b) for a, b in zip(t, s))
            sig = {i: top[bucket[i]] for i in shapes}
        self.mesh_sig = sig

        def movable(b):
            while b > 0:
                if m.body_dofnum[b] > 0:
                    return True
                b = m.body_parentid[b]
            return False

        groups: dict = {}
        self.dropped_static = 0
        for g1, g2, ip in cd.geom_pairs(m):
            if ip >= 0:
                raise NotImplementedError("explicit <pair> contacts are not supported by the grouped MJX collision")
            if not (movable(m.geom_bodyid[g1]) or movable(m.geom_bodyid[g2])):
                self.dropped_static += 1
                continue
            t1, t2 = int(m.geom_type[g1]), int(m.geom_type[g2])
            p1, p2 = m.geom_priority[g1], m.geom_priority[g2]
            condim = int(m.geom_condim[g1] if p1 > p2 else m.geom_condim[g2] if p1 < p2 else max(m.geom_condim[g1], m.geom_condim[g2]))

            def side(g, t):
                if t == G.mjGEOM_BOX:
                    return ("box", 8, 6, 4, 12)
                if t == G.mjGEOM_MESH:
                    return ("mesh",) + sig[int(m.geom_dataid[g])]
                raise NotImplementedError(f"geom type {t} is not supported by the grouped MJX collision")

            if t1 == G.mjGEOM_PLANE:
                s2 = side(g2, t2)
                key = ("plane", s2[0], s2[1], condim)  # plane_convex uses vertices only
            else:
                s1, s2 = side(g1, t1), side(g2, t2)
                if s1 > s2:  # canonical order: (A, B) and (B, A) share a group (normal flips with the geoms)
                    g1, g2, s1, s2 = g2, g1, s2, s1
                key = ("convex", s1, s2, condim)
            groups.setdefault(key, []).append((int(g1), int(g2)))
        self.groups = []
        for key, pairs in sorted(groups.items(), key=lambda kv: (kv[0][-1], str(kv[0]))):
            geom = np.asarray(pairs, np.int64)
            k = len(pairs) if self.max_geom_pairs < 0 else min(len(pairs), self.max_geom_pairs)
            kinds = [None, key[1]] if key[0] == "plane" else [key[1][0], key[2][0]]
            tables = []
            for j, kind in enumerate(kinds):
                if kind != "mesh":  # plane / box: built from the geom size at run time
                    tables.append(None)
                    continue
                rows = []
                for g in geom[:, j]:
                    c = conv[int(m.geom_dataid[g])]
                    rows.append({"vert": pad_rows(c["vert"], key[2])} if key[0] == "plane" else _pad_convex(c, key[1 + j][1:]))
                tables.append({f: np.stack([r[f] for r in rows]) for f in rows[0]})
            self.groups.append({"key": key, "geom": geom, "k": k, "tables": tables})
        # contacts per condim (static): 4 per kept pair, capped by max_contact_points
        per = {}
        for grp in self.groups:
            per[grp["key"][-1]] = per.get(grp["key"][-1], 0) + 4 * grp["k"]
        if self.max_contact_points >= 0:
            per = {c: min(n, self.max_contact_points) for c, n in per.items()}
        self.condim_counts = dict(sorted(per.items()))
        self.dims = np.array(sum(([c] * n for c, n in self.condim_counts.items()), []), dtype=int)
        self.n_pairs = int(sum(len(g["geom"]) for g in self.groups))
        self.n_groups = len(self.groups)

    def summary(self) -> dict:
        return {"groups": self.n_groups, "pairs": self.n_pairs, "pairs_kept": int(sum(g["k"] for g in self.groups)),
                "ncon": int(self.dims.size), "static_pairs_dropped": self.dropped_static, "pad": self.pad}

    # ---- traced part
    def collide(self, m, d):
        import jax
        import jax.numpy as jnp
        from mujoco.mjx._src import collision_convex as cc
        from mujoco.mjx._src import math as mmath
        from mujoco.mjx._src import mesh as mmesh
        from mujoco.mjx._src.collision_types import ConvexInfo, GeomInfo
        from mujoco.mjx._src.types import Contact

        if not self.groups:  # nothing can collide
            return d
        eps = mujoco.mjMINVAL
        by_condim: dict = {}
        for grp in self.groups:
            key, geom, k = grp["key"], grp["geom"], grp["k"]
            sel = None
            gj = jnp.asarray(geom)
            if k < len(geom):  # broadphase: the k pairs with the smallest bounding-sphere gap
                gap = jnp.linalg.norm(d.geom_xpos[geom[:, 1]] - d.geom_xpos[geom[:, 0]], axis=-1) - (
                    m.geom_rbound[geom[:, 0]] + m.geom_rbound[geom[:, 1]])
                _, sel = jax.lax.top_k(-gap, k)
                gj = gj[sel]
            tab = [None if t is None else {f: (jnp.asarray(v) if sel is None else jnp.asarray(v)[sel]) for f, v in t.items()}
                   for t in grp["tables"]]
            g1, g2 = (geom[:, 0], geom[:, 1]) if sel is None else (gj[:, 0], gj[:, 1])  # static gathers when possible

            def convex_info(j, g):
                info = GeomInfo(d.geom_xpos[g], d.geom_xmat[g], m.geom_size[g])
                if tab[j] is None:  # box: MJX's box hull scaled by the geom size
                    b = mmesh.box(info)
                    bc = lambda x: jnp.broadcast_to(x, g.shape + x.shape)
                    return ConvexInfo(b.pos, b.mat, b.size, b.vert, b.face, bc(b.face_normal), bc(b.edge),
                                      bc(b.edge_face_normal))
                t = tab[j]
                return ConvexInfo(info.pos, info.mat, info.size, t["vert"], t["face"], t["face_normal"], t["edge"],
                                  t["edge_face_normal"])

            if key[0] == "plane":
                if tab[1] is None:
                    b = mmesh.box(GeomInfo(d.geom_xpos[g2], d.geom_xmat[g2], m.geom_size[g2]))
                    vert = b.vert
                else:
                    vert = tab[1]["vert"]
                dist, pos, frame = jax.vmap(_plane_convex)(d.geom_xpos[g1], d.geom_xmat[g1], d.geom_xpos[g2],
                                                           d.geom_xmat[g2], vert)
            else:
                c1, c2 = convex_info(0, g1), convex_info(1, g2)

                def cc_one(a, b):
                    dist, pos, n = cc._convex_convex(a, b)
                    return dist, pos, jax.vmap(mmath.make_frame)(n)

                dist, pos, frame = jax.vmap(cc_one)(c1, c2)
            ncon = dist.shape[1]
            dist, pos, frame = dist.reshape(-1), pos.reshape(-1, 3), frame.reshape(-1, 3, 3)
            # contact parameters (collision_driver._contact_groups, geom pairs), from the static pair list
            s1, s2 = geom[:, 0], geom[:, 1]
            margin = m.geom_margin[s1] + m.geom_margin[s2]
            sm1, sm2 = m.geom_solmix[s1], m.geom_solmix[s2]
            mix = sm1 / (sm1 + sm2)
            mix = jnp.where((sm1 < eps) & (sm2 < eps), 0.5, mix)
            mix = jnp.where((sm1 < eps) & (sm2 >= eps), 0.0, mix)
            mix = jnp.where((sm1 >= eps) & (sm2 < eps), 1.0, mix)[:, None]
            friction = jnp.maximum(m.geom_friction[s1], m.geom_friction[s2])
            sr1, sr2 = m.geom_solref[s1], m.geom_solref[s2]
            solref = jnp.where((sr1[:, [0, 0]] > 0) & (sr2[:, [0, 0]] > 0), mix * sr1 + (1 - mix) * sr2, jnp.minimum(sr1, sr2))
            solimp = mix * m.geom_solimp[s1] + (1 - mix) * m.geom_solimp[s2]
            pr1, pr2 = np.asarray(m.geom_priority)[s1], np.asarray(m.geom_priority)[s2]
            pri = pr1 != pr2
            if pri.any():  # the geom with the higher priority gives its parameters
                hi = np.where(pr1 > pr2, s1, s2)[pri]
                friction = friction.at[pri].set(m.geom_friction[hi])
                solref = solref.at[pri].set(m.geom_solref[hi])
                solimp = solimp.at[pri].set(m.geom_solimp[hi])
            friction = friction[:, [0, 0, 1, 2, 2]]
            if sel is not None:
                margin, friction, solref, solimp = (x[sel] for x in (margin, friction, solref, solimp))
            rep = lambda x: jnp.repeat(x, ncon, axis=0)
            by_condim.setdefault(key[-1], []).append(dict(
                dist=dist, pos=pos, frame=frame, includemargin=rep(margin), friction=rep(friction), solref=rep(solref),
                solreffriction=jnp.zeros((dist.shape[0], mujoco.mjNREF), dist.dtype), solimp=rep(solimp), geom=rep(gj)))
        parts = []
        for c, n in self.condim_counts.items():
            cat = {f: jnp.concatenate([p[f] for p in by_condim[c]]) for f in by_condim[c][0]}
            if cat["dist"].shape[0] > n:  # max_contact_points: the n deepest contacts
                _, idx = jax.lax.top_k(-cat["dist"], n)
                cat = {f: v[idx] for f, v in cat.items()}
            parts.append(cat)
        cat = {f: jnp.concatenate([p[f] for p in parts]) for f in parts[0]}
        geom = cat.pop("geom")
        old = d._impl.contact
        contact = Contact(**cat, dim=old.dim, geom1=geom[:, 0], geom2=geom[:, 1], geom=geom, efc_address=old.efc_address)
        return d.tree_replace({"_impl.contact": contact})


def _plane_convex(plane_pos, plane_mat, pos, mat, vert):
    """MJX's plane_convex (collision_convex.py) for one pair, convex vertices given explicitly."""
    import jax.numpy as jnp
    from mujoco.mjx._src import collision_convex as cc
    from mujoco.mjx._src import math as mmath

    plane_local = mat.T @ (plane_pos - pos)
    n = mat.T @ plane_mat[:, 2]
    support = (plane_local - vert) @ n
    idx = cc._manifold_points(vert, support > jnp.maximum(0, support.max() - 1e-3), n)
    p = pos + vert[idx] @ mat.T
    n = plane_mat[:, 2]
    frame = jnp.stack([mmath.make_frame(n)] * 4, axis=0)
    unique = jnp.tril(idx == idx[:, None]).sum(axis=1) == 1
    dist = jnp.where(unique, -support[idx], 1)
    p = p - 0.5 * dist[:, None] * n
    return dist, p, frame


@contextlib.contextmanager
def patched_collision(plan: "GroupedCollision | None"):
    """While active (and ``plan`` is given), MJX's ``collision_driver.collision`` / ``make_condim`` use ``plan``."""
    if plan is None:
        yield
        return
    from mujoco.mjx._src import collision_driver as cd

    orig = cd.collision, cd.make_condim
    cd.collision = plan.collide
    cd.make_condim = lambda m, impl=None: plan.dims.copy()
    try:
        yield
    finally:
        cd.collision, cd.make_condim = orig

