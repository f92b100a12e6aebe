"""Synthetic featured surfaces with known canonical poses, for alignment tests, benchmarks and the
calibration of the confidence model.

A *family* is an asymmetric shape made of primitives in the canonical object frame (+x LEFT,
+y BACK, +z TOP, box centre at the origin): "mug" (cylinder + handle at the back, where the
orientation rules and the synthetic world's mug put it: BACK = "along stand grab one hand grab away
from function"), "chair"
(seat + backrest at the back + legs), "lshape" (two boxes), "box" (a box whose proportions only
appearance disambiguates). An *instance* varies the family's proportions. Features are a smooth
random function (random Fourier features, shared by the family) of the vertex's canonical
position normalised by the instance's box extent, so corresponding parts of different instances
look alike; each vertex gets up to K views with independent noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from every9d.errors import InputError, require
from every9d.features.featured_surface import FeaturedSurface
from every9d.geometry import OBJ, Similarity, random_rotations, world_frame

FAMILIES = ("mug", "chair", "lshape", "box")


def _trimesh():
    return require("trimesh", "render", "synthetic alignment surfaces")


def family_mesh(family: str, proportions: np.ndarray | None = None):
    """The family's mesh in its canonical frame (metres), centred on its bounding box.

    `proportions` (3,) multiplies the family's nominal dimensions (1 = nominal).
    """
    tm = _trimesh()
    p = np.ones(3) if proportions is None else np.asarray(proportions, dtype=np.float64)
    parts = []
    if family == "mug":
        r, h = 0.4 * p[0], 1.0 * p[2]
        parts.append(tm.creation.cylinder(radius=r, height=h, sections=48))
        handle = tm.creation.torus(major_radius=0.25 * h, minor_radius=0.05, major_sections=32, minor_sections=12)
        handle.apply_transform(tm.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))  # ring in the yz plane
        handle.apply_translation([0, r + 0.1 * p[1], 0])
        parts.append(handle)
    elif family == "chair":
        w, d, hs, hb = 0.9 * p[0], 0.8 * p[1], 0.5 * p[2], 0.7 * p[2]
        parts.append(tm.creation.box(extents=[w, d, 0.08], transform=tm.transformations.translation_matrix([0, 0, hs])))
        parts.append(
            tm.creation.box(
                extents=[w, 0.08, hb], transform=tm.transformations.translation_matrix([0, d / 2, hs + hb / 2])
            )
        )
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(
                    tm.creation.box(
                        extents=[0.07, 0.07, hs],
                        transform=tm.transformations.translation_matrix(
                            [sx * (w / 2 - 0.05), sy * (d / 2 - 0.05), hs / 2]
                        ),
                    )
                )
    elif family == "lshape":
        a, b, c = 1.0 * p[0], 0.5 * p[1], 0.25 * p[2]
        parts.append(tm.creation.box(extents=[a, b, c]))
        parts.append(
            tm.creation.box(
                extents=[0.3 * a, b, 0.9 * p[2]],
                transform=tm.transformations.translation_matrix([a / 2 - 0.15 * a, 0, c / 2 + 0.45 * p[2]]),
            )
        )
    elif family == "box":
        parts.append(tm.creation.box(extents=[1.0 * p[0], 0.8 * p[1], 0.6 * p[2]]))
    else:
        raise InputError(f"synthetic family {family!r}: expected one of {FAMILIES}")
    mesh = parts[0] if len(parts) == 1 else tm.boolean.union(parts, engine="manifold")
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2)
    return mesh


def feature_field(family: str, dim: int, frequency: float = 1.0, seed: int = 0):
    """A smooth random function u (N, 3) -> (N, dim), shared by all instances of a family."""
    rng = np.random.default_rng([seed, FAMILIES.index(family) if family in FAMILIES else 99])
    W = rng.normal(size=(3, dim)) * (2 * np.pi * frequency)
    b = rng.uniform(0, 2 * np.pi, size=dim)
    return lambda u: np.sin(np.asarray(u) @ W + b).astype(np.float32)


@dataclass
class SyntheticInstance:
    """A featured surface and its ground truth.

    world_from_obj: rigid, source world <- canonical; extent: (3,) box size in world units;
    world_from_canonical: the similarity (including the world's unit scale) applied to the
    canonical mesh (metres) to make world points.
    """

    surface: FeaturedSurface
    world_from_obj: Similarity
    extent: np.ndarray
    world_from_canonical: Similarity
    family: str
    proportions: np.ndarray
    meta: dict = field(default_factory=dict)


def make_instance(
    family: str,
    rng: np.random.Generator | int,
    video_id: str = "",
    n_vertices: int = 500,
    n_views: int = 8,
    feature_dim: int = 64,
    view_noise: float = 0.3,
    geometry_noise: float = 0.005,
    proportion_jitter: float = 0.1,
    proportions: np.ndarray | None = None,
    drop_side: tuple[int, float, float] | None = None,
    unobserved_fraction: float = 0.1,
    random_pose: bool = True,
    unit_range: tuple[float, float] = (0.5, 2.0),
    feature_seed: int = 0,
    n_object_points: int = 2000,
) -> SyntheticInstance:
    """Sample a featured surface of one instance.

    Args:
        proportions: (3,) instance proportions; None = 1 + U(-jitter, jitter) per axis.
        drop_side: (axis, sign, fraction): remove the vertices and object points whose canonical
            coordinate along `axis` is on the `sign` side and within `fraction` of the extent from
            that face (e.g. (2, -1, 0.15) removes the bottom 15%, as for an object on a table).
        unobserved_fraction: share of the remaining vertices with no feature view.
        random_pose: apply a random rotation, translation and unit scale (in `unit_range`).
    """
    rng = np.random.default_rng(rng)
    tm = _trimesh()
    if proportions is None:
        proportions = 1.0 + rng.uniform(-proportion_jitter, proportion_jitter, size=3)
    mesh = family_mesh(family, proportions)
    extent = mesh.extents.astype(np.float64)
    seed = int(rng.integers(2**31))
    verts, _ = tm.sample.sample_surface_even(mesh, n_vertices, seed=seed)
    if len(verts) < n_vertices:  # even sampling may return fewer points
        extra, _ = tm.sample.sample_surface(mesh, n_vertices - len(verts), seed=seed + 1)
        verts = np.concatenate([verts, extra])
    verts = np.asarray(verts, dtype=np.float64)
    obj_pts = np.asarray(tm.sample.sample_surface(mesh, n_object_points, seed=seed + 2)[0], dtype=np.float64)

    def keep_mask(P):
        if drop_side is None:
            return np.ones(len(P), bool)
        axis, sign, frac = drop_side
        face = sign * extent[axis] / 2
        return np.abs(P[:, axis] - face) > frac * extent[axis]

    verts = verts[keep_mask(verts)]
    obj_pts = obj_pts[keep_mask(obj_pts)]
    diam = float(np.linalg.norm(extent))
    verts = verts + rng.normal(scale=geometry_noise * diam, size=verts.shape)
    obj_pts = obj_pts + rng.normal(scale=geometry_noise * diam, size=obj_pts.shape)

    field_fn = feature_field(family, feature_dim, seed=feature_seed)
    base = field_fn(verts / extent)  # (V, D), position normalised by the instance's box
    V = len(verts)
    n_obs_views = rng.integers(1, n_views + 1, size=V)
    n_obs_views[rng.random(V) < unobserved_fraction] = 0
    valid = np.arange(n_views)[None, :] < n_obs_views[:, None]
    feats = base[:, None, :] + rng.normal(scale=view_noise, size=(V, n_views, feature_dim)).astype(np.float32)
    feats[~valid] = 0.0

    if random_pose:
        R = random_rotations(1, rng)[0]
        t = rng.uniform(-2, 2, size=3)
        units = float(np.exp(rng.uniform(np.log(unit_range[0]), np.log(unit_range[1]))))
    else:
        R, t, units = np.eye(3), np.zeros(3), 1.0
    video_id = video_id or f"{family}/{seed}"
    world_from_canonical = Similarity(R=R, t=t, scale=units, dst=world_frame(video_id), src="canonical")
    surface = FeaturedSurface(
        video_id=video_id,
        vertices=world_from_canonical.apply(verts).astype(np.float32),
        faces=np.zeros((0, 3), np.int64),
        features=feats.astype(np.float32),
        valid=valid,
        object_points=world_from_canonical.apply(obj_pts).astype(np.float32),
        meta={"synthetic": family},
    )
    return SyntheticInstance(
        surface=surface,
        world_from_obj=Similarity(R=R, t=t, scale=1.0, dst=world_frame(video_id), src=OBJ),
        extent=extent * units,
        world_from_canonical=world_from_canonical,
        family=family,
        proportions=np.asarray(proportions, dtype=np.float64),
    )


def true_ref_from_src(src: SyntheticInstance, ref: SyntheticInstance) -> Similarity:
    """The similarity that maps the source's canonical frame onto the reference's: identity rotation
    and box centres matched in the canonical frames, scale = geometric mean of the extent ratios."""
    ratio = float(
        np.exp(
            np.mean(
                np.log((ref.extent / ref.world_from_canonical.scale) / (src.extent / src.world_from_canonical.scale))
            )
        )
    )
    canon = Similarity(scale=ratio, dst="canonical", src="canonical")
    # the two instances' canonical frames are the same frame (that is what alignment recovers)
    return ref.world_from_canonical @ canon @ src.world_from_canonical.inverse()
