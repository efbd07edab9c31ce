"""Pinhole cameras and pose conventions (numpy).

Poses in this project are camera-to-world 4x4 matrices in the OpenGL / nerfstudio convention
(x right, y up, the camera looking along -z), as stored in `transforms.json`. OpenCV / COLMAP use
x right, y down, looking along +z; the two differ by flipping the camera's y and z axes.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

# Right-multiplying a camera-to-world matrix by this flips camera y and z: OpenGL <-> OpenCV.
GL_CV_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels; pixel centres sit at half-integers (u = col + 0.5)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def matrix(self) -> np.ndarray:
        """K: [3, 3]."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """The same camera resampled to an image of `width` x `height` pixels."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, width, height)

    def to_json(self) -> dict:
        return {"fl_x": self.fx, "fl_y": self.fy, "cx": self.cx, "cy": self.cy, "w": self.width, "h": self.height}

    @staticmethod
    def from_json(d: dict) -> "Intrinsics":
        return Intrinsics(float(d["fl_x"]), float(d["fl_y"]), float(d["cx"]), float(d["cy"]), int(d["w"]), int(d["h"]))

    @staticmethod
    def of_frame(transforms: dict, frame: dict) -> "Intrinsics":
        """A transforms.json frame's camera: its own fl_x, fl_y, cx, cy, w, h over the ones all frames share
        (nerfstudio's convention); KeyError names one neither gives."""
        return Intrinsics.from_json({**transforms, **frame})

    def as_dict(self) -> dict:
        return asdict(self)


def view_camera(frame_intrinsics: list[Intrinsics]) -> Intrinsics:
    """The camera new views of a scene are rendered with: its frames' camera, or for a rig of several cameras
    the one of median focal length (its typical field of view)."""
    return sorted(frame_intrinsics, key=lambda i: i.fx)[len(frame_intrinsics) // 2]


def opengl_to_opencv(c2w: np.ndarray) -> np.ndarray:
    """c2w: [..., 4, 4] OpenGL -> OpenCV (involution: also converts back)."""
    return c2w @ GL_CV_FLIP


opencv_to_opengl = opengl_to_opencv


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """OpenGL camera-to-world [4, 4] at `eye` looking at `target`."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    true_up = np.cross(back, right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, true_up, back, eye
    return c2w


def world_to_camera_cv(c2w_gl: np.ndarray) -> np.ndarray:
    """World-to-camera [4, 4] in OpenCV axes from an OpenGL camera-to-world [4, 4]."""
    return np.linalg.inv(opengl_to_opencv(c2w_gl))


def project(points: np.ndarray, c2w_gl: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points [N, 3] -> (pixels [N, 2] in continuous coords, depth [N] along the view axis)."""
    w2c = world_to_camera_cv(c2w_gl)
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    uv = cam @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uv[:, :2] / uv[:, 2:3]
    return uv, z


def pixel_grid(width: int, height: int) -> np.ndarray:
    """Pixel-centre coordinates [H, W, 2] (u, v) = (col + 0.5, row + 0.5)."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    return np.stack([u, v], axis=-1)


def pixel_rays(c2w_gl: np.ndarray, intr: Intrinsics, uv: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World rays through pixels: origins [..., 3], unit directions [..., 3]; uv [..., 2] defaults to all centres."""
    if uv is None:
        uv = pixel_grid(intr.width, intr.height)
    d_cam = np.stack(
        [(uv[..., 0] - intr.cx) / intr.fx, -(uv[..., 1] - intr.cy) / intr.fy, -np.ones(uv.shape[:-1])], axis=-1
    )
    d = d_cam @ c2w_gl[:3, :3].T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = np.broadcast_to(c2w_gl[:3, 3], d.shape)
    return o, d
