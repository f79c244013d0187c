"""Mesh processing shared by the robot converters (divla_drake/robots): crease-aware normals."""

from __future__ import annotations

import numpy as np


def crease_shaded(mesh):
    """Copy of ``mesh`` with per-corner normals that are smooth across creases under 30 deg.

    Curved shells then look round and CAD edges stay crisp. Done in numpy because trimesh's
    ``smooth_shade``/vertex normals want scipy, which is not installed (and its presence must
    not change the cache's bytes).
    """
    import trimesh

    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # Area-weighted.
    area = np.linalg.norm(fn, axis=1)
    f, fn, unit = f[area > 1e-14], fn[area > 1e-14], fn[area > 1e-14] / area[area > 1e-14, None]
    # All (corner, face sharing the corner's vertex) pairs, grouped through a sort by vertex.
    cv, cf = f.ravel(), np.repeat(np.arange(len(f)), 3)
    order = np.argsort(cv, kind="stable")
    deg = np.bincount(cv, minlength=len(v))
    first = np.cumsum(deg) - deg
    n_pairs = deg[cv]
    corner = np.repeat(np.arange(len(cv)), n_pairs)
    rank = np.arange(n_pairs.sum()) - np.repeat(np.cumsum(n_pairs) - n_pairs, n_pairs)
    other = cf[order[first[cv[corner]] + rank]]
    keep = np.einsum("ij,ij->i", unit[cf[corner]], unit[other]) >= np.cos(np.radians(30))
    normals = np.zeros((len(cv), 3))
    np.add.at(normals, corner[keep], fn[other[keep]])  # Own face always kept: dot = 1.
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    # Re-share corners with equal position and normal (np.unique sorts: deterministic).
    key = np.round(np.hstack([v[cv], normals]), 9)
    key, inverse = np.unique(key, axis=0, return_inverse=True)
    return trimesh.Trimesh(key[:, :3], inverse.reshape(-1, 3), vertex_normals=key[:, 3:],
                           process=False)
