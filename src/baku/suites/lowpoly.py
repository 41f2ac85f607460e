"""Fewer triangles to draw: the mesh simplification behind the ``lowpoly`` render setting.

At 84x84 pixels a Meta-World frame costs Mesa's llvmpipe ~14 ms on a 2-core CPU, and ~11 ms of
it is the vertex stage of the Sawyer's 67k mesh triangles (drawing the same scene with the mesh
geoms hidden takes ~3 ms): far more triangles than the frame has pixels (7k). Rendering is what
collection and pixel evaluation spend most of their time on, so ``lowpoly`` draws simplified
meshes: ~7k triangles, ~6 ms a frame, and images that differ from ``fast``'s by 1-2 grey
levels on average, along the arm's edges and shading (docs/metaworld.md, "Render settings").

Only the *rendered* triangles change. meshoptimizer's ``simplify`` collapses edges onto existing
vertices and returns a subset of triangles over the original vertex array, so the vertices
stay where the compiler put them: collision hulls (which index ``mesh_vert``), inertias and
every other compiled quantity are untouched, and the physics is bit-identical (tested). What
would change is a ray cast against a mesh (``mj_ray`` walks its faces), which is why a model
with rangefinder sensors is refused.

Each mesh keeps its first ``facenum'`` face slots for the simplified triangles and its
``mesh_facenum`` shrinks to that; per-corner normals and texture coordinates follow the
vertex each corner now names (its first corner's in the original mesh).
"""

from __future__ import annotations

import numpy as np

from baku.suites.base import SuiteError

FACE_RATIO = 0.1
"""Target: at most this fraction of each mesh's triangles (the error bound may stop it earlier)."""
MAX_ERROR = 0.02
"""Largest geometric deviation meshoptimizer may introduce, as a fraction of the mesh's extent."""
MIN_FACES = 200
"""Meshes with fewer triangles are left as they are: they cost nothing to draw."""


class LowpolyUnavailable(SuiteError):
    """The ``lowpoly`` setting needs meshoptimizer, which is not installed."""


def _meshoptimizer():
    try:
        import meshoptimizer
    except ImportError:
        from baku.install import install_hint

        raise LowpolyUnavailable("the lowpoly render setting needs the meshoptimizer package: "
                                 f"{install_hint('metaworld')} (or pip install meshoptimizer)") from None
    return meshoptimizer


def _first_corner(faces: np.ndarray, per_corner: np.ndarray, nvert: int) -> np.ndarray:
    """int[nvert]: for each vertex, the ``per_corner`` value of its first corner (-1 if unused).

    faces, per_corner: int[F, 3].
    """
    flat = faces.reshape(-1)
    verts, first = np.unique(flat, return_index=True)
    out = np.full(nvert, -1, dtype=np.int64)
    out[verts] = per_corner.reshape(-1)[first]
    return out


def simplify_triangles(faces: np.ndarray, verts: np.ndarray, ratio: float = FACE_RATIO,
                       error: float = MAX_ERROR) -> np.ndarray:
    """A simplified triangle list over the same vertices.

    faces: int[F, 3] indices into ``verts``; verts: float[V, 3]. Returns int32[F', 3], F' <= F,
    every index one of ``faces``'s (no vertex is moved or added).
    """
    mo = _meshoptimizer()
    idx = np.ascontiguousarray(faces, dtype=np.uint32).reshape(-1)
    pos = np.ascontiguousarray(verts, dtype=np.float32)
    dst = np.zeros_like(idx)
    target = max(3, 3 * int(len(faces) * ratio))
    n = mo.simplify(dst, idx, pos, target_index_count=target, target_error=float(error))
    return dst[:n].reshape(-1, 3).astype(np.int32)


def _welded(faces: np.ndarray, verts: np.ndarray, normals: np.ndarray):
    """(faces over one representative per group of vertices at one position, the group's mean normal per
    representative). Meshes stored one vertex per corner (LIBERO's) have no shared edges for ``simplify`` to
    collapse; welded, they do. Welding by texture coordinate too kept UV seams as borders and simplified
    almost nothing (LIBERO-10 task 0: 415k -> 407k triangles), so a representative's texture coordinate is
    its first corner's: textures slip along seams. faces: int[F, 3] into ``verts``; normals: float[V, 3] (each
    vertex's first corner's). Returns (faces int[F, 3] over the representatives' positions float[U, 3], the
    representatives' vertex ids int[U], normals float[V, 3]); simplify over the compact positions (unreferenced
    duplicates made meshoptimizer keep almost every triangle)."""
    _, first, inverse = np.unique(np.round(np.asarray(verts, np.float64), 6), axis=0, return_index=True,
                                  return_inverse=True)
    inverse = inverse.reshape(-1)
    mean = np.zeros((len(first), 3))
    np.add.at(mean, inverse, normals)
    mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-12)
    out = np.array(normals, dtype=np.float64)
    out[first] = mean
    return inverse[faces], np.ascontiguousarray(verts[first]), first, out


def simplify_render_meshes(model, ratio: float = FACE_RATIO, error: float = MAX_ERROR, weld: bool = False,
                           meshes=None) -> dict:
    """Rewrite ``model``'s mesh faces in place; call before the first renderer is made for it.

    ``weld``: simplify over welded vertices (``_welded``), for meshes stored one vertex per corner.
    ``meshes``: the mesh ids to simplify (None = all).

    Returns ``{"faces_before": int, "faces_after": int, "meshes": int}`` (meshes simplified).
    Raises SuiteError for a model with rangefinder sensors (their rays hit mesh faces).
    """
    import mujoco

    if model.nsensor and np.any(model.sensor_type == mujoco.mjtSensor.mjSENS_RANGEFINDER):
        raise SuiteError("the lowpoly render setting rewrites mesh faces, which rangefinder sensors cast rays "
                         "against; this model has rangefinders, so use the fast setting")
    before = after = changed = 0
    for mid in range(model.nmesh):
        fa, fn = int(model.mesh_faceadr[mid]), int(model.mesh_facenum[mid])
        va, vn = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
        before += fn
        if fn < MIN_FACES or (meshes is not None and mid not in meshes):
            after += fn
            continue
        faces = np.array(model.mesh_face[fa:fa + fn])
        normal_of = _first_corner(faces, np.array(model.mesh_facenormal[fa:fa + fn]), vn)
        textured = model.mesh_texcoordnum[mid] > 0
        tex_of = _first_corner(faces, np.array(model.mesh_facetexcoord[fa:fa + fn]), vn) if textured else None
        verts = model.mesh_vert[va:va + vn]
        if weld:
            na = int(model.mesh_normaladr[mid])
            welded, pos, first, smooth = _welded(faces, verts, model.mesh_normal[na + np.maximum(normal_of, 0)])
            new = first[simplify_triangles(welded, pos, ratio, error)]
        else:
            new = simplify_triangles(faces, verts, ratio, error)
        if len(new) == 0 or len(new) >= fn:
            after += fn
            continue
        model.mesh_facenormal[fa:fa + len(new)] = normal_of[new]
        if weld:  # the representatives' normal slots take their groups' mean (only they are drawn now)
            used = np.unique(new)
            model.mesh_normal[na + normal_of[used]] = smooth[used]
        if textured:
            model.mesh_facetexcoord[fa:fa + len(new)] = tex_of[new]
        model.mesh_face[fa:fa + len(new)] = new
        model.mesh_facenum[mid] = len(new)
        after += len(new)
        changed += 1
    return {"faces_before": before, "faces_after": after, "meshes": changed}
