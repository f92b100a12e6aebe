"""Pinhole camera.

Convention (written once, here): the camera frame is OpenCV's, +x right, +y down, +z forward
(into the scene). `K` is in pixels with the principal point measured from the top-left corner of
the top-left pixel (pixel (0, 0) covers [0, 1) x [0, 1), its centre is at (0.5, 0.5)).
`cam_from_world` acts on column vectors: X_cam = R @ X_world + t. Image size is (width, height)
in pixels. Other conventions (PyTorch3D/CO3D, ...) are converted in `every9d.formats`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from every9d.errors import InputError
from every9d.geometry.transforms import Similarity


@dataclass(frozen=True)
class Camera:
    """A calibrated pinhole camera.

    Attributes:
        K: (3, 3) intrinsics in pixels, [[fx, s, cx], [0, fy, cy], [0, 0, 1]].
        cam_from_world: rigid `Similarity` (scale 1) from world to OpenCV camera coordinates; its
            `src` names the world frame (e.g. "world:<video>", see `every9d.geometry.frame_names`;
            "world" when the creator did not name it) and its `dst` is always "cam".
        width, height: image size in pixels.
    """

    K: np.ndarray
    cam_from_world: Similarity
    width: int
    height: int

    def __post_init__(self):
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise InputError(f"Camera.K: expected a finite (3, 3) matrix, got shape {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1) > 1e-9 or np.any(K[1:, 0] != 0) or K[2, 1] != 0:
            raise InputError(
                f"Camera.K: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}"
            )
        if abs(self.cam_from_world.scale - 1.0) > 1e-9:
            raise InputError("Camera.cam_from_world must be rigid (scale 1)")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise InputError(f"Camera: image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(
            self, "cam_from_world", self.cam_from_world.renamed(dst="cam", src=self.cam_from_world.src or "world")
        )

    @classmethod
    def from_Rt(cls, K, R, t, width: int, height: int, world: str = "world") -> Camera:
        return cls(K=K, cam_from_world=Similarity(R=R, t=t, dst="cam", src=world), width=width, height=height)

    @property
    def world(self) -> str:
        """The name of the world frame this camera is posed in."""
        return self.cam_from_world.src

    def in_world(self, world: str) -> Camera:
        """The same camera with its world frame named `world` (a statement about the data, not a transform)."""
        return Camera(self.K, self.cam_from_world.renamed(src=world), self.width, self.height)

    @classmethod
    def look_at(cls, eye, target, up, K, width: int, height: int) -> Camera:
        """Camera at `eye` looking at `target`; `up` is the world direction that appears up in the image."""
        eye = np.asarray(eye, dtype=np.float64)
        z = np.asarray(target, dtype=np.float64) - eye
        z /= np.linalg.norm(z)
        x = np.cross(z, np.asarray(up, dtype=np.float64))  # right = forward x up (+y is down)
        if np.linalg.norm(x) < 1e-9:
            raise InputError("Camera.look_at: up is parallel to the viewing direction")
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])  # rows: camera axes in world coordinates
        return cls.from_Rt(K, R, -R @ eye, width, height)

    @property
    def R(self) -> np.ndarray:
        return self.cam_from_world.R

    @property
    def t(self) -> np.ndarray:
        return self.cam_from_world.t

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, (3,)."""
        return -self.R.T @ self.t

    @property
    def world_from_cam(self) -> Similarity:
        return self.cam_from_world.inverse()

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project (N, 3) world points: returns pixel coordinates (N, 2) and depth z_cam (N,)."""
        Xc = self.cam_from_world.apply(points_world)
        z = Xc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw = Xc @ self.K.T
            uv = uvw[..., :2] / uvw[..., 2:3]
        return uv, z

    def unproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) and z-depth (N,) back to world points (N, 3)."""
        uv = np.asarray(uv, dtype=np.float64)
        ones = np.ones(uv.shape[:-1] + (1,))
        rays = np.concatenate([uv, ones], axis=-1) @ np.linalg.inv(self.K).T
        Xc = rays * np.asarray(depth, dtype=np.float64)[..., None]
        return self.world_from_cam.apply(Xc)

    def in_image(self, uv: np.ndarray) -> np.ndarray:
        """Boolean mask (N,) of pixel coordinates that fall inside the image."""
        return (uv[..., 0] >= 0) & (uv[..., 0] < self.width) & (uv[..., 1] >= 0) & (uv[..., 1] < self.height)

    def scaled(self, factor: float) -> Camera:
        """The same camera for an image resized by `factor` (both axes)."""
        S = np.diag([factor, factor, 1.0])
        return Camera(S @ self.K, self.cam_from_world, round(self.width * factor), round(self.height * factor))

    def to_dict(self) -> dict:
        return {
            "K": self.K.tolist(),
            "R": self.R.tolist(),
            "t": self.t.tolist(),
            "width": self.width,
            "height": self.height,
            "world": self.world,
        }

    @classmethod
    def from_dict(cls, d: dict) -> Camera:
        return cls.from_Rt(
            np.asarray(d["K"]),
            np.asarray(d["R"]),
            np.asarray(d["t"]),
            int(d["width"]),
            int(d["height"]),
            world=str(d.get("world", "world")),
        )


def world_up(cameras) -> np.ndarray:
    """The world direction that is up for the person filming, (3,) unit: minus the sum of the cameras' image
    y axes (OpenCV: +y points down the image). People hold the camera upright, so over an orbit the tilt
    towards the object cancels and the sum points against gravity. Raises InputError without cameras or
    where the axes cancel out (a camera turned upside down for half the video)."""
    ys = np.array([np.asarray(c.R, dtype=np.float64)[1] for c in cameras]).reshape(-1, 3)
    if len(ys) == 0:
        raise InputError("world_up: no cameras")
    u = -ys.sum(axis=0)
    n = float(np.linalg.norm(u))
    if n < 1e-6 * len(ys):
        raise InputError("world_up: the cameras' up directions cancel out")
    return u / n
