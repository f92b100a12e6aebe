"""Exact intersection volume and IoU of oriented 3D boxes, vectorised over pairs.

A box is `frame_from_box` rotation R (3, 3), centre c (3,) and full extent e (3,) (see
`every9d.geometry.box`). Batched arguments are R (N, 3, 3), c (N, 3), e (N, 3); a single box
(R (3, 3), c (3,), e (3,)) broadcasts against N.

Method (exact up to rounding, no sampling). The boundary of A ∩ B is made of the faces of A clipped
by B's six half-spaces and the faces of B clipped by A's. Each face is clipped in its own 2D face
coordinates (a rectangle, Sutherland-Hodgman, one half-plane at a time, masks over all faces of all
pairs; a clipped convex quad has at most 4 + 6 vertices), and the volume follows from the divergence
theorem, V = 1/3 * sum over faces of area * (n . p), with the origin at the centre of the pair's
smaller box and the geometry expressed relative to it (stable for boxes far from the origin; every
face that contributes is within reach of that centre, so nothing large cancels).

Nearly coplanar faces (the failure point of per-face clipping: an A face and a B face on one
plane would each be clipped by the other's plane at rounding noise, counting the shared region twice,
once, or not at all) are treated jointly: when the plane of a B face g is within `JOINT_TILT` of
parallel to an A face f and crosses f (within `ROUNDING_MARGIN` * scale), f is clipped by B's other
planes only (polygon P0), then once by g (P1 = f's share). g's share, projected onto f, is P0 minus
P1 when the outward normals agree and P1 itself when they are opposite (the boxes touch), and g is
not clipped on its own. Both shares thus come from one rounding of the line where the planes cross,
so coplanar faces with the same normal count once, touching faces give 0 (for touching boxes a
volume within the rounding noise of the face positions is set to 0), and slightly tilted faces stay
accurate.

The smaller box is always the reference (ties broken lexicographically), so the result is exactly
symmetric in its arguments. Intersections are clamped to [0, min(vol A, vol B)], so IoU is in [0, 1].
Accuracy (tests/test_iou.py): within 1e-14 of a Qhull reference for generic, coplanar, touching,
nested, identical and far-from-origin (1e6) pairs; faces tilted against each other by 1e-11 .. 1e-6
rad give IoUs that follow the exact, linear dependence on the tilt within 1e-13.

`intersection_volume_qhull` is an independent, slow reference (scipy Qhull) for tests and benchmarks.
"""

from __future__ import annotations

import numpy as np

from every9d.errors import InputError
from every9d.geometry.rotations import ORTHONORMAL_TOL, project_to_rotation

# A face of A and a face of B are treated jointly when their planes are within JOINT_TILT (radians)
# of parallel and the plane of B's face passes within ROUNDING_MARGIN * scale of A's face
# (scale = |c_B - c_A| + |e_A| / 2 + |e_B| / 2; rounding noise is ~1e-16 * scale).
JOINT_TILT = 1e-6
ROUNDING_MARGIN = 1e-12
# Pairs per kernel call: bounds the temporary memory (~10 kB per pair).
CHUNK_PAIRS = 8192

# Face / half-space index f = 2 * axis + (sign > 0), the same order for faces and half-spaces.
# Face (k, s) has 2D coordinates (u, w) along the box axes (k + 1) % 3 and (k + 2) % 3.
_AX = np.array([0, 0, 1, 1, 2, 2])
_SG = np.array([-1.0, 1.0, -1.0, 1.0, -1.0, 1.0])
_U = (_AX + 1) % 3
_W = (_AX + 2) % 3
# The face rectangle, counter-clockwise in (u, w): (-a, -b), (a, -b), (a, b), (-a, b).
_RECT_U = np.array([-1.0, 1.0, 1.0, -1.0])
_RECT_W = np.array([-1.0, -1.0, 1.0, 1.0])


# ----------------------------------------------------------------------------- input checks


def _check_boxes(R, c, e, name: str):
    """Validate boxes; returns R (n, 3, 3), c (n, 3), half extents h (n, 3) and `single` (bool)."""
    try:
        R = np.asarray(R, dtype=np.float64)
        c = np.asarray(c, dtype=np.float64)
        e = np.asarray(e, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: R, center and extent must be arrays of numbers ({exc})") from exc
    if R.ndim < 2 or R.shape[-2:] != (3, 3) or c.ndim < 1 or c.shape[-1] != 3 or e.ndim < 1 or e.shape[-1] != 3:
        raise InputError(
            f"{name}: expected R (N, 3, 3) or (3, 3), center (N, 3) or (3,), extent (N, 3) or (3,); "
            f"got R {R.shape}, center {c.shape}, extent {e.shape}"
        )
    try:
        lead = np.broadcast_shapes(R.shape[:-2], c.shape[:-1], e.shape[:-1])
    except ValueError as exc:
        raise InputError(
            f"{name}: R {R.shape}, center {c.shape} and extent {e.shape} have different numbers of boxes"
        ) from exc
    if len(lead) > 1:
        raise InputError(f"{name}: expected a single box or a 1-D batch of boxes, got batch shape {lead}")
    single = len(lead) == 0
    n = 1 if single else lead[0]
    R = np.broadcast_to(R, (n, 3, 3))
    c = np.broadcast_to(c, (n, 3))
    e = np.broadcast_to(e, (n, 3))

    bad = ~np.all(np.isfinite(c), axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"{name}[{i}].center: expected 3 finite numbers, got {c[i]}")
    bad = ~np.all(np.isfinite(e) & (e > 0), axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"{name}[{i}].extent: expected 3 positive finite side lengths, got {e[i]}")
    finite = np.all(np.isfinite(R), axis=(1, 2))
    if not finite.all():
        i = int(np.argmin(finite))
        raise InputError(f"{name}[{i}].R: contains NaN or infinite values")
    err = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = (err > ORTHONORMAL_TOL) | (np.abs(det - 1.0) > ORTHONORMAL_TOL)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(
            f"{name}[{i}].R: not a rotation matrix (max |R^T R - I| = {err[i]:.2e}, det = {det[i]:.6f}; "
            f"expected orthonormal within {ORTHONORMAL_TOL:g} and det +1)"
        )
    # Accepted-but-inexact rotations are snapped to SO(3) so that the faces are exactly a box.
    loose = err > 1e-12
    if loose.any():
        R = R.copy()
        R[loose] = project_to_rotation(R[loose])
    return R, c, e / 2.0, single


def _broadcast_pairs(a, b, fn: str):
    """Broadcast two checked box batches (R, c, h, single) against each other to N pairs."""
    na, nb = len(a[0]), len(b[0])
    if na != nb and not (a[3] or b[3]):
        raise InputError(f"{fn}: box batches have different lengths {na} and {nb} (one may be a single box)")
    n = nb if a[3] else na
    A = tuple(np.broadcast_to(x, (n,) + x.shape[1:]) for x in a[:3])
    B = tuple(np.broadcast_to(x, (n,) + x.shape[1:]) for x in b[:3])
    return A, B


# ----------------------------------------------------------------------------- kernel


def _face_lines(M, q, h_self, h_other):
    """Half-planes cut on each face of box P by each half-space of box Q, in the face's (u, w).

    M (n, 3, 3): Q's axes in P's frame (columns); q (n, 3): q_j = (Q's centre - P's centre) . (Q's
    axis j); h_self, h_other (n, 3): half extents of P and Q.
    Returns alpha, beta, gamma (n, 6 faces, 6 half-spaces): the face point (u, w) lies in the
    half-space iff alpha * u + beta * w - gamma <= 0 (a signed distance: the normals are unit).
    """
    F = _AX[:, None]
    J = _AX[None, :]
    tau = _SG[None, None, :]
    sig = _SG[None, :, None]
    alpha = tau * M[:, _U[:, None], J]
    beta = tau * M[:, _W[:, None], J]
    gamma = h_other[:, _AX][:, None, :] + tau * (q[:, _AX][:, None, :] - sig * M[:, F, J] * h_self[:, _AX][:, :, None])
    return alpha, beta, gamma


def _clip(V, alpha, beta, gamma, width: int):
    """Sutherland-Hodgman: clip polygons V (k, W) by alpha*u + beta*w <= gamma, each (k,).

    Vertices are complex numbers u + i*w. Polygons are padded with copies of their last vertex
    (so a roll closes them); an empty polygon is all zeros. Returns the clipped polygons
    (k, max(width, needed)) and their vertex counts (k,).
    """
    k, W = V.shape
    s = alpha[:, None] * V.real + beta[:, None] * V.imag - gamma[:, None]
    Vn = np.roll(V, -1, axis=1)
    sn = np.roll(s, -1, axis=1)
    inside = s <= 0
    cross = inside != (sn <= 0)
    cand = np.empty((k, W, 2), dtype=complex)
    cand[..., 0] = V
    # Where cross is true, s and sn have opposite signs (one may be 0), so t is in [0, 1]; elsewhere
    # the candidate is discarded (it may be inf/nan).
    with np.errstate(divide="ignore", invalid="ignore"):
        cand[..., 1] = V + (s / (s - sn)) * (Vn - V)
    keep = np.empty((k, W, 2), dtype=bool)
    keep[..., 0] = inside & (V != Vn)  # a repeated vertex (padding) is kept once
    keep[..., 1] = cross
    keep = keep.reshape(k, 2 * W)
    # Compact the kept candidates to the front (order preserved; the rest go to a dump slot), then
    # pad with the last kept vertex.
    pos = np.cumsum(keep, axis=1)
    count = pos[:, -1]
    need = max(int(count.max()), 1)
    base = (need + 1) * np.arange(k)[:, None]
    dest = np.where(keep, pos - 1, need) + base
    buf = np.zeros(k * (need + 1), dtype=complex)
    buf[dest.ravel()] = cand.ravel()
    out_w = max(width, need)
    idx = np.minimum(np.arange(out_w)[None, :], np.maximum(count - 1, 0)[:, None]) + base
    return buf[idx], count


def _polygon_area(V):
    """Signed (counter-clockwise positive) areas of padded complex polygons V (k, W)."""
    r = V - V[:, :1]
    terms = (np.conj(r) * np.roll(r, -1, axis=1)).imag
    # Left to right, so that the padding (exact zero terms) cannot change the rounding.
    area = np.zeros(len(V))
    for j in range(terms.shape[1]):
        area += terms[:, j]
    return 0.5 * area


def _canonical_order(RA, cA, hA, RB, cB, hB):
    """True where B must be the reference box: smaller volume first, ties lexicographic."""
    n = len(RA)
    kA = np.concatenate([np.prod(hA, axis=1)[:, None], hA, cA, RA.reshape(n, 9)], axis=1)
    kB = np.concatenate([np.prod(hB, axis=1)[:, None], hB, cB, RB.reshape(n, 9)], axis=1)
    ne = kA != kB
    first = np.argmax(ne, axis=1)
    r = np.arange(n)
    return ne[r, first] & (kB[r, first] < kA[r, first])


def _intersection_kernel(RA, cA, hA, RB, cB, hB):
    """Intersection volumes (n,) of validated boxes (R (n,3,3), c (n,3), half extents h (n,3))."""
    n = len(RA)
    if n == 0:
        return np.zeros(0)
    swap = _canonical_order(RA, cA, hA, RB, cB, hB)
    if swap.any():
        sw = swap[:, None]
        RA, RB = np.where(sw[..., None], RB, RA), np.where(sw[..., None], RA, RB)
        cA, cB = np.where(sw, cB, cA), np.where(sw, cA, cB)
        hA, hB = np.where(sw, hB, hA), np.where(sw, hA, hB)

    M = np.einsum("nji,njk->nik", RA, RB)  # B's axes in A's frame (columns)
    c = np.einsum("nji,nj->ni", RA, cB - cA)  # B's centre in A's frame
    q = np.einsum("nji,nj->ni", M, c)  # ... along B's axes
    scale = np.linalg.norm(c, axis=1) + np.linalg.norm(hA, axis=1) + np.linalg.norm(hB, axis=1)

    aA, bA, gA = _face_lines(M, q, hA, hB)  # A's faces vs B's half-spaces (n, 6, 6)
    aB, bB, gB = _face_lines(np.swapaxes(M, 1, 2), -c, hB, hA)  # B's faces vs A's half-spaces
    # Half-range of the signed distance over each face rectangle.
    rA = np.abs(aA) * hA[:, _U][:, :, None] + np.abs(bA) * hA[:, _W][:, :, None]
    rB = np.abs(aB) * hB[:, _U][:, :, None] + np.abs(bB) * hB[:, _W][:, :, None]

    # Joint pairs (A face f, B face g): nearly parallel planes whose intersection line crosses (or
    # nearly crosses) f. Both faces' shares of that plane are taken from one clip of f (see module doc).
    thick = np.minimum(hA[:, _AX][:, :, None], hB[:, _AX][:, None, :])
    eta = ROUNDING_MARGIN * scale[:, None, None]
    joint = (np.hypot(aA, bA) <= JOINT_TILT) & (np.abs(gA) <= rA + eta) & (rA + np.abs(gA) < thick)
    has_partner = joint.any(axis=2)  # (n, 6) A faces
    partner = np.argmax(joint, axis=2)
    # Cosine between the outward normals of A face f and B face g.
    cosine = _SG[None, :, None] * _SG[None, None, :] * M[:, _AX[:, None], _AX[None, :]]

    # Per face: a half-space that excludes the whole rectangle kills it; one that contains it is inert.
    cutA = (rA - gA > 0) & ~joint
    deadA = ((-rA - gA > 0) & ~joint).any(axis=2)
    cutB = rB - gB > 0
    deadB = (-rB - gB > 0).any(axis=2) | joint.any(axis=1)

    # Distance from A's centre to each face's plane along its outward normal.
    dA = hA[:, _AX]
    dB = _SG[None, :] * q[:, _AX] + hB[:, _AX]

    liveA = ~deadA
    liveB = ~deadB
    owner = np.concatenate([np.nonzero(liveA)[0], np.nonzero(liveB)[0]])
    if owner.size == 0:
        return np.zeros(n)
    alpha = np.concatenate([aA[liveA], aB[liveB]])
    beta = np.concatenate([bA[liveA], bB[liveB]])
    gamma = np.concatenate([gA[liveA], gB[liveB]])
    cut = np.concatenate([cutA[liveA], cutB[liveB]])
    d = np.concatenate([dA[liveA], dB[liveB]])
    half_u = np.concatenate([hA[:, _U][liveA], hB[:, _U][liveB]])
    half_w = np.concatenate([hA[:, _W][liveA], hB[:, _W][liveB]])

    # Room for 4 + 6 vertices (a convex quad cut 6 times); _clip widens it if rounding needs more.
    V = np.empty((len(owner), 10), dtype=complex)
    V[:, :4] = _RECT_U[None, :] * half_u[:, None] + 1j * (_RECT_W[None, :] * half_w[:, None])
    V[:, 4:] = V[:, 3:4]
    count = np.full(len(V), 4)
    # Step r clips every polygon by its r-th cutting plane, so that step works on polygons of at
    # most 4 + r vertices (each polygon is trimmed to the widest in its step).
    rows, planes = np.nonzero(cut)
    rank = (np.cumsum(cut, axis=1) * cut)[rows, planes]
    order = np.argsort(rank, kind="stable")
    bounds = np.searchsorted(rank[order], np.arange(1, 8))
    for r in range(6):
        step = order[bounds[r] : bounds[r + 1]]
        if step.size == 0:
            break
        sel, p = rows[step], planes[step]
        w = max(int(count[sel].max()), 1)
        out, count[sel] = _clip(V[sel, :w], alpha[sel, p], beta[sel, p], gamma[sel, p], V.shape[1])
        if out.shape[1] > V.shape[1]:
            V = np.concatenate([V, np.repeat(V[:, -1:], out.shape[1] - V.shape[1], axis=1)], axis=1)
        V[sel] = out
    area = _polygon_area(V)
    contrib = area * d

    # Joint A faces: P0 = f clipped by B's other planes (area0); f's share is P0 clipped by g (area1);
    # g's share, projected onto f, is the rest of P0 (same normals) or the same region (opposite).
    pf, pp = np.nonzero(has_partner & liveA)
    if pf.size:
        jrows = np.nonzero(has_partner[liveA])[0]  # the same faces, as rows of the flat arrays
        g = partner[pf, pp]
        a0 = area[jrows]
        P1, _ = _clip(V[jrows], aA[pf, pp, g], bA[pf, pp, g], gA[pf, pp, g], V.shape[1])
        a1 = _polygon_area(P1)
        cos = cosine[pf, pp, g]
        dg = dB[pf, g] / np.abs(cos)  # g's share has area (projected area) / |cos|
        df = dA[pf, pp]
        # Written so that the split of P0 (uncertain when the planes coincide) is multiplied by a
        # small number: df - dg and df + dg are ~0 for coplanar and touching faces.
        contrib[jrows] = np.where(cos > 0, a0 * dg + a1 * (df - dg), a1 * (df + dg))

    vol = np.bincount(owner, weights=contrib, minlength=n) / 3.0
    # Touching boxes (a joint pair with opposite normals): a volume within the rounding noise of the
    # faces' positions (slivers ~eps * scale wide) is 0.
    touching = (joint & (cosine < 0)).any(axis=(1, 2))
    if touching.any():
        rect = 4 * half_u * half_w
        floor = 4 * np.finfo(float).eps * scale * np.bincount(owner, weights=rect, minlength=n)
        vol[touching & (vol <= floor)] = 0.0
    vmax = np.minimum(np.prod(2 * hA, axis=1), np.prod(2 * hB, axis=1))
    return np.clip(vol, 0.0, vmax)


def _volumes_and_union(A, B):
    """Chunked kernel over broadcast pairs; returns intersections and unions (n,)."""
    n = len(A[0])
    inter = np.empty(n)
    for s in range(0, n, CHUNK_PAIRS):
        sl = slice(s, s + CHUNK_PAIRS)
        inter[sl] = _intersection_kernel(*(x[sl] for x in A), *(x[sl] for x in B))
    union = np.prod(2 * A[2], axis=1) + np.prod(2 * B[2], axis=1) - inter
    return inter, union


# ----------------------------------------------------------------------------- public API


def box_intersection_volume_pairs(R1, c1, e1, R2, c2, e2) -> np.ndarray:
    """Exact intersection volumes (N,) of box pairs (R (N,3,3), c (N,3), e (N,3) full extents).

    Either side may be a single box (R (3,3), c (3,), e (3,)), broadcast against the other.
    Raises InputError naming the box (`box1[i]` / `box2[i]`) and field for degenerate input.
    """
    a = _check_boxes(R1, c1, e1, "box1")
    b = _check_boxes(R2, c2, e2, "box2")
    A, B = _broadcast_pairs(a, b, "box_intersection_volume_pairs")
    return _volumes_and_union(A, B)[0]


def box_iou_pairs(R1, c1, e1, R2, c2, e2) -> np.ndarray:
    """Exact IoU (N,) in [0, 1] of box pairs, elementwise; shapes as `box_intersection_volume_pairs`."""
    a = _check_boxes(R1, c1, e1, "box1")
    b = _check_boxes(R2, c2, e2, "box2")
    A, B = _broadcast_pairs(a, b, "box_iou_pairs")
    inter, union = _volumes_and_union(A, B)
    return np.clip(inter / union, 0.0, 1.0)


def box_iou(R1, c1, e1, R2, c2, e2, chunk_pairs: int = CHUNK_PAIRS) -> np.ndarray:
    """IoU matrix (N, M) of every box of the first batch (N boxes) against every box of the second (M)."""
    R1, c1, h1, _ = _check_boxes(R1, c1, e1, "boxes1")
    R2, c2, h2, _ = _check_boxes(R2, c2, e2, "boxes2")
    n, m = len(R1), len(R2)
    out = np.empty((n, m))
    if n == 0 or m == 0:
        return out
    rows = max(1, int(chunk_pairs) // m)
    for s in range(0, n, rows):
        i = np.repeat(np.arange(s, min(s + rows, n)), m)
        j = np.tile(np.arange(m), len(i) // m)
        inter, union = _volumes_and_union((R1[i], c1[i], h1[i]), (R2[j], c2[j], h2[j]))
        out[s : s + rows] = np.clip(inter / union, 0.0, 1.0).reshape(-1, m)
    return out


def iou(box_a, box_b) -> float:
    """Exact IoU of two `Box3D` (expressed in the same frame)."""
    if box_a.frame and box_b.frame and box_a.frame != box_b.frame:
        raise InputError(f"iou: boxes are in different frames ({box_a.frame!r} vs {box_b.frame!r})")
    a = _check_boxes(box_a.R, box_a.center, box_a.extent, "box_a")
    b = _check_boxes(box_b.R, box_b.center, box_b.extent, "box_b")
    inter, union = _volumes_and_union(a[:3], b[:3])
    return float(np.clip(inter[0] / union[0], 0.0, 1.0))


def intersection_volume_qhull(R1, c1, e1, R2, c2, e2) -> float:
    """Reference intersection volume of ONE pair via scipy: Chebyshev centre (linprog), Qhull
    half-space intersection and convex-hull volume. Slow (~ms); independent of the kernel above.

    Coordinates are taken relative to the midpoint of the two centres. An intersection whose
    inscribed ball has radius <= 1e-12 * scale (touching, disjoint) has volume 0.
    """
    import scipy.optimize as optimize
    import scipy.spatial as spatial

    R1, c1, e1, R2, c2, e2 = (np.asarray(x, dtype=np.float64) for x in (R1, c1, e1, R2, c2, e2))
    origin = (c1 + c2) / 2
    normals, offsets = [], []
    for R, c, e in ((R1, c1, e1), (R2, c2, e2)):
        for axis in range(3):
            for sign in (-1.0, 1.0):
                nrm = sign * R[:, axis]
                normals.append(nrm)
                offsets.append(nrm @ (c - origin) + e[axis] / 2)
    N = np.array(normals)
    b = np.array(offsets)
    scale = np.linalg.norm(c1 - c2) + np.linalg.norm(e1) + np.linalg.norm(e2)
    # max r s.t. n_i . x + r <= b_i (unit normals): the largest inscribed ball.
    res = optimize.linprog(
        np.array([0.0, 0.0, 0.0, -1.0]),
        A_ub=np.hstack([N, np.ones((12, 1))]),
        b_ub=b,
        bounds=[(None, None)] * 3 + [(0, None)],
        method="highs",
    )
    radius = res.x[3] if res.status == 0 else 0.0
    if radius <= 1e-12 * scale:
        return 0.0
    try:
        hs = spatial.HalfspaceIntersection(np.hstack([N, -b[:, None]]), res.x[:3])
    except spatial.QhullError:
        # Qhull wants the point clearly inside; a sliver this thin has volume ~radius * scale**2.
        if radius <= 1e-9 * scale:
            return 0.0
        raise
    return float(spatial.ConvexHull(hs.intersections).volume)
