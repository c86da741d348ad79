"""Image reading, invalid-depth handling, resizing, undistortion and colour-to-depth registration.

Resizing follows the pixel-centre convention (pixel j covers [j - 0.5, j + 0.5] and its centre maps to
(j + 0.5) s - 0.5), the same rule `Camera.resized` applies to the intrinsics:

- colour: bilinear with antialiasing (`torch.nn.functional.interpolate(..., antialias=True)`), which
  is plain bilinear when enlarging and a triangle-filter area average when shrinking, so downscaled
  images do not alias;
- depth and labels: nearest neighbour, the source pixel whose area holds the target pixel's centre
  (never blends depths across an edge into a floating surface, never invents class ids).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image, UnidentifiedImageError
from torch import Tensor

from slam.render.camera import Camera
from treegen.errors import TreegenError

# A uint16 depth of 65535 is a saturated/invalid reading in every format we read (7-Scenes documents it).
UINT16_INVALID = 65535
_READ_ERRORS = (OSError, SyntaxError, ValueError, UnidentifiedImageError, Image.DecompressionBombError)


class DatasetError(TreegenError):
    """A dataset that cannot be read as asked; the message names the file, line or frame."""


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the file header, without decoding the pixels."""
    if path.suffix == ".npy":
        shape = _npy_array(path, mmap=True).shape
        return int(shape[1]), int(shape[0])
    try:
        with Image.open(path) as img:
            return img.size
    except FileNotFoundError as exc:
        raise DatasetError(f"missing image {path}") from exc
    except _READ_ERRORS as exc:
        raise DatasetError(f"cannot read image {path}: {exc}") from exc


def _decode(path: Path) -> Image.Image:
    try:
        with Image.open(path) as img:
            img.load()
            return img.copy()
    except FileNotFoundError as exc:
        raise DatasetError(f"missing image {path}") from exc
    except _READ_ERRORS as exc:
        raise DatasetError(f"corrupt or unreadable image {path}: {exc}") from exc


def _npy_array(path: Path, mmap: bool = False) -> np.ndarray:
    try:
        array = np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except FileNotFoundError as exc:
        raise DatasetError(f"missing depth file {path}") from exc
    except (OSError, ValueError) as exc:
        raise DatasetError(f"corrupt or unreadable depth file {path}: {exc}") from exc
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if array.ndim != 2:
        raise DatasetError(f"depth file {path}: expected a 2-D array, got shape {array.shape}")
    return array


def read_color(path: Path) -> np.ndarray:  # [H, W, 3] uint8
    img = _decode(path)
    if img.mode not in ("RGB", "RGBA", "L", "P", "CMYK", "YCbCr", "LA"):
        raise DatasetError(f"colour image {path}: unsupported pixel format {img.mode!r} (expected 8-bit RGB)")
    return np.array(img.convert("RGB"))


def read_depth(path: Path, scale: float) -> np.ndarray:  # [H, W] float32 metres, 0 = invalid
    """A depth map in metres: 16-bit PNG divided by `scale`, or a .npy already in metres."""
    if path.suffix == ".npy":
        metres = _npy_array(path).astype(np.float32)
    else:
        img = _decode(path)
        if img.mode not in ("I;16", "I;16B", "I;16L", "I"):
            raise DatasetError(
                f"depth image {path}: pixel format {img.mode!r}; expected a single-channel 16-bit PNG"
            )
        raw = np.asarray(img)
        metres = raw.astype(np.float32) / np.float32(scale)
        metres[(raw == 0) | (raw == UINT16_INVALID)] = 0.0
    metres[~np.isfinite(metres) | (metres < 0)] = 0.0
    return metres


def read_labels(path: Path) -> np.ndarray:  # [H, W] int64 class ids
    img = _decode(path)
    if img.mode not in ("L", "P", "I;16", "I;16B", "I;16L", "I"):
        raise DatasetError(
            f"label image {path}: pixel format {img.mode!r}; expected one channel of class ids (8 or 16 bit)"
        )
    labels = np.asarray(img).astype(np.int64)
    if labels.min(initial=0) < 0:
        raise DatasetError(f"label image {path}: negative class ids")
    return labels


def color_to_tensor(color: np.ndarray) -> Tensor:  # [H, W, 3] uint8 -> [3, H, W] float32 in [0, 1]
    return torch.from_numpy(np.ascontiguousarray(color)).permute(2, 0, 1).float().div_(255.0)


def resize_color(color: Tensor, width: int, height: int) -> Tensor:  # [3, h, w] -> [3, height, width]
    if color.shape[1:] == (height, width):
        return color.contiguous()
    out = F.interpolate(
        color[None], size=(height, width), mode="bilinear", align_corners=False, antialias=True
    )
    return out[0].clamp_(0.0, 1.0)


def nearest_source_index(size_in: int, size_out: int) -> np.ndarray:  # [size_out] int64
    """Source pixel of each target pixel: the one containing the target centre (pixel-centre rule)."""
    centres = (np.arange(size_out, dtype=np.float64) + 0.5) * (size_in / size_out)
    return np.minimum(np.floor(centres).astype(np.int64), size_in - 1)


def resize_nearest(image: np.ndarray, width: int, height: int) -> np.ndarray:  # [h, w] -> [height, width]
    h, w = image.shape[:2]
    if (h, w) == (height, width):
        return np.ascontiguousarray(image)
    rows = nearest_source_index(h, height)
    cols = nearest_source_index(w, width)
    return np.ascontiguousarray(image[rows[:, None], cols[None, :]])


def distort_points(
    x: np.ndarray, y: np.ndarray, distortion: tuple[float, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's radial-tangential model (k1, k2, p1, p2[, k3]) on normalised image coordinates."""
    k1, k2, p1, p2, k3 = (tuple(distortion) + (0.0,) * 5)[:5]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def undistort(
    color: np.ndarray,  # [H, W, 3] uint8
    depth: np.ndarray,  # [H, W] float32 metres
    camera: Camera,
    distortion: tuple[float, ...],
) -> tuple[np.ndarray, np.ndarray]:  # same shapes, resampled onto the ideal pinhole `camera`
    """Resample a distorted image pair onto the undistorted pinhole camera with the same intrinsics.

    Colour is sampled bilinearly; depth by nearest neighbour, 0 where the source lies outside the image.
    """
    height, width = depth.shape
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    xd, yd = distort_points((u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, distortion)
    src_u = xd * camera.fx + camera.cx
    src_v = yd * camera.fy + camera.cy
    color_out = sample_color(color, src_u, src_v)
    iu = np.floor(src_u + 0.5).astype(np.int64)
    iv = np.floor(src_v + 0.5).astype(np.int64)
    inside = (iu >= 0) & (iu < width) & (iv >= 0) & (iv < height)
    depth_out = np.zeros_like(depth)
    depth_out[inside] = depth[iv[inside], iu[inside]]
    return color_out, depth_out


@dataclass(frozen=True)
class ColorRegistration:
    """Where the colour camera sits relative to the depth camera of an unregistered RGB-D sensor."""

    color_camera: Camera  # intrinsics of the colour images at their native size
    depth_to_color: np.ndarray  # [4, 4] rigid transform from depth-camera to colour-camera coordinates


def register_color_to_depth(
    color: np.ndarray,  # [Hc, Wc, 3] uint8, seen by registration.color_camera
    depth: np.ndarray,  # [H, W] float32 metres, 0 = invalid, seen by depth_camera
    depth_camera: Camera,
    registration: ColorRegistration,
) -> np.ndarray:  # [H, W, 3] uint8: the colour of each depth pixel
    """Resample the colour image onto the depth camera's pixel grid (bilinear).

    Each depth pixel is lifted to 3D with its depth, moved into the colour camera and projected there.
    Pixels without depth use the median depth of the frame (the parallax of a few centimetres of
    baseline changes little with the exact depth); a frame without any depth uses points at infinity,
    where only the rotation and the intrinsics matter. Pixels landing outside the colour image take the
    nearest border colour.
    """
    height, width = depth.shape
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    x = (u - depth_camera.cx) / depth_camera.fx
    y = (v - depth_camera.cy) / depth_camera.fy
    rays = np.stack([x, y, np.ones_like(u)], -1)  # [H, W, 3]
    valid = depth > 0
    rotation = registration.depth_to_color[:3, :3]
    translation = registration.depth_to_color[:3, 3]
    if valid.any():
        z = np.where(valid, depth, np.median(depth[valid])).astype(np.float64)
        points = (rays * z[..., None]) @ rotation.T + translation
    else:
        points = rays @ rotation.T
    cam = registration.color_camera
    src_u = points[..., 0] / points[..., 2] * cam.fx + cam.cx
    src_v = points[..., 1] / points[..., 2] * cam.fy + cam.cy
    return sample_color(color, src_u, src_v)


def sample_color(
    color: np.ndarray,  # [h, w, 3] uint8
    src_u: np.ndarray,  # [H, W] float64 source column of each output pixel
    src_v: np.ndarray,  # [H, W] float64 source row
) -> np.ndarray:  # [H, W, 3] uint8, bilinear; sources outside the image take the nearest border colour
    height, width = color.shape[:2]
    grid = torch.from_numpy(
        np.stack([(2.0 * src_u + 1.0) / width - 1.0, (2.0 * src_v + 1.0) / height - 1.0], -1)
    )
    color_t = torch.from_numpy(np.ascontiguousarray(color)).permute(2, 0, 1)[None].double()
    sampled = F.grid_sample(color_t, grid[None], mode="bilinear", padding_mode="border", align_corners=False)
    return sampled[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()
