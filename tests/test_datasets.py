"""Dataset loaders: real data where present (skipped otherwise) and tiny fake datasets written here."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from scipy.spatial.transform import Rotation

from slam.data import DatasetError, detect_format, images, open_sequence, parse_frames, parse_resolution
from slam.paths import data_root
from slam.render.camera import Camera

REPLICA = data_root() / "replica-room0"
SEVEN_SCENES = data_root() / "7scenes-redkitchen"
W, H = 8, 6


# ------------------------------------------------------------------------------------------- helpers
def write_color(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fmt = "JPEG" if path.suffix == ".jpg" else "PNG"
    Image.fromarray(rgb.astype(np.uint8)).save(
        path, format=fmt, **({"quality": 100} if fmt == "JPEG" else {})
    )


def write_u16(path: Path, array: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(array.astype(np.uint16)).save(path)


def ramp_rgb(i: int, w: int = W, h: int = H) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x * 30 % 256, y * 40 % 256, np.full_like(x, 10 * i)], axis=-1)


def depth_raw(i: int, w: int = W, h: int = H, base: int = 5000) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w]
    return base + 100 * i + 10 * x + y


def pose(i: int) -> np.ndarray:
    p = np.eye(4)
    p[:3, :3] = Rotation.from_euler("xyz", [0.1 * i, -0.05 * i, 0.02]).as_matrix()
    p[:3, 3] = [0.1 * i, -0.2, 1.5 + 0.01 * i]
    return p


def make_replica(root: Path, n: int = 4, cam: dict | None = None, skip_depth: int | None = None) -> Path:
    for i in range(n):
        write_color(root / "results" / f"frame{i:06d}.png", ramp_rgb(i))
        if i != skip_depth:
            write_u16(root / "results" / f"depth{i:06d}.png", depth_raw(i))
    (root / "traj.txt").write_text(
        "".join(" ".join(f"{v:.18e}" for v in pose(i).ravel()) + "\n" for i in range(n))
    )
    camera = cam or {"w": W, "h": H, "fx": 5.0, "fy": 6.0, "cx": 3.5, "cy": 2.5, "scale": 1000.0}
    (root / "cam_params.json").write_text(json.dumps({"camera": camera}))
    return root


def make_tum(root: Path) -> Path:
    rgb_times = [0.0 + 0.0333 * i for i in range(5)]
    depth_times = [t + 0.004 for t in rgb_times[:3]] + [rgb_times[4] + 0.03]  # 3: none, 4: too far
    rgb_lines = ["# color images", "# timestamp filename"]
    depth_lines = ["# depth maps"]
    for i, t in enumerate(rgb_times):
        write_color(root / "rgb" / f"{t:.6f}.png", ramp_rgb(i, 640, 480))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
    for i, t in enumerate(depth_times):
        write_u16(root / "depth" / f"{t:.6f}.png", depth_raw(i, 640, 480, base=5000 * (i + 1)))
        depth_lines.append(f"{t:.6f} depth/{t:.6f}.png")
    gt_lines = ["# ground truth trajectory"]
    for k in range(16):  # 100 Hz from t = 0.01 .. 0.16
        t = 0.01 + 0.01 * k
        q = Rotation.from_euler("z", 0.1 * k).as_quat()
        gt_lines.append(f"{t:.4f} {0.1 * k:.4f} 0.0000 1.0000 {q[0]:.6f} {q[1]:.6f} {q[2]:.6f} {q[3]:.6f}")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    return root


def make_scannet(root: Path, n: int = 3, bad_pose: int | None = None) -> Path:
    k_depth = np.array([[5.0, 0, 3.5, 0], [0, 5.5, 2.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    (root / "intrinsic").mkdir(parents=True)
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", k_depth)
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt", k_depth * [[2], [2], [1], [1]])
    for i in range(n):
        write_color(root / "color" / f"{i}.jpg", np.full((2 * H, 2 * W, 3), 40 * i + 20))
        write_u16(root / "depth" / f"{i}.png", depth_raw(i))
        labels = np.kron(np.arange(H * W).reshape(H, W) % 5 + 1, np.ones((2, 2)))  # constant 2x2 blocks
        write_u16(root / "label-filt" / f"{i}.png", labels)
        p = np.full((4, 4), -np.inf) if i == bad_pose else pose(i)
        (root / "pose").mkdir(exist_ok=True)
        np.savetxt(root / "pose" / f"{i}.txt", p)
    return root


def make_folder(root: Path, n: int = 3, depth_kind: str = "png", intrinsics: str = "5 6 3.5 2.5") -> Path:
    for i in range(n):
        write_color(root / "rgb" / f"img{i}.png", ramp_rgb(i))
        if depth_kind == "png":
            write_u16(root / "depth" / f"img{i}.png", depth_raw(i))
        else:
            (root / "depth").mkdir(exist_ok=True)
            np.save(root / "depth" / f"img{i}.npy", depth_raw(i).astype(np.float32) / 1000.0)
    (root / "intrinsics.txt").write_text(intrinsics + "\n")
    return root


# ------------------------------------------------------------------------------------------ real data
@pytest.mark.skipif(not REPLICA.is_dir(), reason="real Replica room0 not present")
def test_replica_room0_real_data():
    seq = open_sequence(REPLICA)
    assert (seq.format, len(seq), seq.has_poses, seq.has_semantics) == ("replica", 20, True, False)
    assert seq.camera == Camera(600.0, 600.0, 599.5, 339.5, 1200, 680)
    assert seq.depth_scale == 6553.5
    frame = seq.frame(0)
    assert frame.color.shape == (3, 680, 1200) and frame.color.dtype == torch.float32
    assert frame.depth.shape == (1, 680, 1200)
    valid = frame.depth[frame.depth > 0]
    assert 1.0 < float(valid.min()) and float(valid.max()) < 5.5  # README: depth range 1.2-5.0 m
    first_line = (REPLICA / "traj.txt").read_text().splitlines()[0]
    # Rotations are projected onto SO(3) on load: equal to the file up to its rounding drift.
    np.testing.assert_allclose(
        frame.pose.numpy(), np.array(first_line.split(), dtype=np.float64).reshape(4, 4), rtol=0, atol=1e-4
    )

    small = open_sequence(REPLICA, resolution=(600, 340), frames="5:15:5")
    assert small.frame_indices == [5, 10]
    assert small.camera == Camera(300.0, 300.0, 299.5, 169.5, 600, 340)
    f = small.frame(1)
    assert f.index == 10 and f.color.shape == (3, 340, 600) and f.depth.shape == (1, 340, 600)
    full = seq.frame(10).depth[0].numpy()
    np.testing.assert_array_equal(f.depth[0].numpy(), full[1::2, 1::2])  # nearest: source pixel 2 i + 1


@pytest.mark.skipif(not SEVEN_SCENES.is_dir(), reason="real 7-Scenes redkitchen not present")
def test_sevenscenes_redkitchen_real_data():
    assert detect_format(SEVEN_SCENES) == "7scenes"
    seq = open_sequence(SEVEN_SCENES, resolution="320x240", frames="0:400:100")
    assert seq.frame_indices == [0, 100, 200, 300] and seq.has_poses and not seq.has_semantics
    assert seq.native_camera == Camera(585.0, 585.0, 320.0, 240.0, 640, 480)
    assert seq.camera == Camera(292.5, 292.5, 159.75, 119.75, 320, 240)
    frame = seq.frame(1)
    assert frame.timestamp == pytest.approx(100 / 30)
    raw = np.asarray(Image.open(SEVEN_SCENES / "frame-000100.depth.png"))
    native = open_sequence(SEVEN_SCENES, frames="100:101").frame(0).depth[0].numpy()
    invalid = (raw == 0) | (raw == 65535)
    assert invalid.any() and np.all(native[invalid] == 0)
    np.testing.assert_allclose(native[~invalid], raw[~invalid] / 1000.0, rtol=1e-6)
    np.testing.assert_allclose(
        frame.pose.numpy(), np.loadtxt(SEVEN_SCENES / "frame-000100.pose.txt"), rtol=0, atol=1e-3
    )


# ------------------------------------------------------------------------------------ fake: replica
def test_replica_layout_reads_every_field(tmp_path):
    root = make_replica(tmp_path / "seq", n=4)
    (root / "semantic_class").mkdir()
    for i in range(4):  # no zero padding, as the Replica semantic renders are named
        write_u16(root / "semantic_class" / f"semantic_class_{i}.png", np.full((H, W), 90 + i))
    (root / "results" / "depth000000_vis.png").write_bytes(b"unrelated")  # extra files are ignored
    (root / "notes.txt").write_text("unrelated")
    seq = open_sequence(root)
    assert seq.format == "replica" and seq.has_semantics and seq.has_poses
    assert seq.camera == Camera(5.0, 6.0, 3.5, 2.5, W, H) and seq.depth_scale == 1000.0
    f = seq.frame(2)
    np.testing.assert_allclose(f.depth[0].numpy(), depth_raw(2) / 1000.0, rtol=1e-6)
    np.testing.assert_allclose(f.color.permute(1, 2, 0).numpy(), ramp_rgb(2) / 255.0, atol=1e-7)
    assert f.semantics.dtype == torch.int64 and torch.all(f.semantics == 92)
    np.testing.assert_allclose(f.pose.numpy(), pose(2), atol=1e-12)
    assert [fr.index for fr in seq] == [0, 1, 2, 3]
    np.testing.assert_allclose(seq.gt_poses()[3], pose(3), atol=1e-12)


def test_replica_defaults_and_parent_cam_params(tmp_path):
    root = make_replica(tmp_path / "scenes" / "room0", n=2)
    params = json.loads((root / "cam_params.json").read_text())
    (root / "cam_params.json").unlink()
    (tmp_path / "scenes" / "cam_params.json").write_text(json.dumps(params))  # as NICE-SLAM ships it
    assert open_sequence(root).camera == Camera(5.0, 6.0, 3.5, 2.5, W, H)
    (tmp_path / "scenes" / "cam_params.json").unlink()
    with pytest.raises(DatasetError, match=r"depth000000\.png is 8x6, but there is no cam_params.*1200x680"):
        open_sequence(root)


def test_replica_missing_depth_and_bad_cam_params(tmp_path):
    root = make_replica(tmp_path / "a", n=3, skip_depth=1)
    with pytest.raises(DatasetError, match=r"no depth image.*frames 1\b"):
        open_sequence(root)
    root = make_replica(tmp_path / "b", n=2, cam={"w": W, "h": H, "fx": 5.0, "fy": 6.0, "cx": 3.5})
    with pytest.raises(DatasetError, match=r"cam_params\.json: missing key 'camera\.cy'"):
        open_sequence(root)


def test_replica_gaps_and_nan_pose_are_skipped_with_warnings(tmp_path, caplog):
    root = make_replica(tmp_path / "seq", n=5)
    for name in ("frame000002.png", "depth000002.png"):
        (root / "results" / name).unlink()
    lines = (root / "traj.txt").read_text().splitlines()
    lines[3] = " ".join(["nan"] * 16)
    (root / "traj.txt").write_text("\n".join(lines) + "\n")
    with caplog.at_level(logging.WARNING, logger="slam.data"):
        seq = open_sequence(root)
    assert seq.frame_indices == [0, 1, 4]
    assert "gaps (missing 2)" in caplog.text
    assert "NaN/inf" in caplog.text and "3 (traj.txt, pose 4)" in caplog.text


def test_size_mismatch_corrupt_image_and_zero_depth(tmp_path, caplog):
    root = make_replica(tmp_path / "size", n=2)
    write_color(root / "results" / "frame000001.png", ramp_rgb(1, w=W + 2))
    seq = open_sequence(root)
    with pytest.raises(DatasetError, match=r"frame 1: colour image .*frame000001\.png is 10x6 .* is 8x6"):
        seq.frame(1)

    root = make_replica(tmp_path / "corrupt", n=2)
    (root / "results" / "frame000001.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    with pytest.raises(DatasetError, match=r"frame000001\.png"):
        open_sequence(root).frame(1)

    root = make_replica(tmp_path / "zero", n=2)
    write_u16(root / "results" / "depth000001.png", np.zeros((H, W)))
    with caplog.at_level(logging.WARNING, logger="slam.data"):
        frame = open_sequence(root).frame(1)
    assert torch.all(frame.depth == 0)
    assert "frame 1" in caplog.text and "depth000001.png" in caplog.text and "no valid pixel" in caplog.text


def test_invalid_depth_values_become_zero(tmp_path):
    root = make_replica(tmp_path / "seq", n=1)
    raw = depth_raw(0)
    raw[0, 0], raw[1, 1] = 0, 65535
    write_u16(root / "results" / "depth000000.png", raw)
    depth = open_sequence(root).frame(0).depth[0].numpy()
    assert depth[0, 0] == 0 and depth[1, 1] == 0 and depth[2, 2] == pytest.approx(raw[2, 2] / 1000.0)

    root = make_folder(tmp_path / "npy", n=1, depth_kind="npy")
    metres = np.load(root / "depth" / "img0.npy")
    metres[0, :3] = [np.nan, np.inf, -1.0]
    np.save(root / "depth" / "img0.npy", metres)
    depth = open_sequence(root).frame(0).depth[0].numpy()
    assert np.all(depth[0, :3] == 0) and depth[0, 3] == pytest.approx(metres[0, 3])


# ---------------------------------------------------------------------------------- frame selection
def test_frame_selection_uses_dataset_indices(tmp_path):
    root = make_replica(tmp_path / "seq", n=10)
    assert open_sequence(root, frames="2:8:3").frame_indices == [2, 5]
    assert open_sequence(root, frames=slice(-3, None)).frame_indices == [7, 8, 9]
    assert open_sequence(root, frames=":2").frame_indices == [0, 1]
    with pytest.raises(DatasetError, match=r"keeps no frame .*indices 0\.\.9"):
        open_sequence(root, frames="20:30")
    assert parse_frames("0:400:2") == slice(0, 400, 2)
    assert parse_frames(" : 50 ") == slice(None, 50, None)
    for bad in ("5", "a:b", "0:10:0", "0:10:-1"):
        with pytest.raises(DatasetError, match="frames"):
            parse_frames(bad)
    assert parse_resolution("320x240") == (320, 240)
    for bad in ("320", "0x240", "320*240"):
        with pytest.raises(DatasetError, match="resolution"):
            parse_resolution(bad)


# ---------------------------------------------------------------------------------------- resizing
def test_resize_rules(tmp_path):
    root = make_replica(tmp_path / "seq", n=1)
    seq = open_sequence(root, resolution=(4, 3))
    assert seq.camera == Camera(2.5, 3.0, 1.5, 1.0, 4, 3)  # c' = (c + 0.5) s - 0.5, f' = f s
    f = seq.frame(0)
    np.testing.assert_allclose(f.depth[0].numpy(), depth_raw(0)[1::2, 1::2] / 1000.0, rtol=1e-6)  # nearest

    checker = (np.indices((6, 8)).sum(axis=0) % 2).astype(np.float32)
    small = images.resize_color(torch.from_numpy(np.stack([checker] * 3)), 4, 3)
    np.testing.assert_allclose(small.numpy(), 0.5, atol=0.02)  # antialiased: no aliasing to 0 or 1
    big = images.resize_color(torch.tensor([[[0.0, 1.0]]] * 3), 4, 1)
    np.testing.assert_allclose(big[0, 0].numpy(), [0.0, 0.25, 0.75, 1.0], atol=1e-6)  # bilinear
    labels = np.array([[1, 2, 3]])
    np.testing.assert_array_equal(images.resize_nearest(labels, 6, 1), [[1, 1, 2, 2, 3, 3]])


def test_undistortion_keeps_principal_point_and_moves_edges():
    cam = Camera(100.0, 100.0, 31.5, 23.5, 64, 48)
    color = np.zeros((48, 64, 3), dtype=np.uint8)
    color[:, :32] = 200
    depth = np.tile(np.arange(64, dtype=np.float32), (48, 1))
    c0, d0 = images.undistort(color, depth, cam, (0.0, 0.0, 0.0, 0.0, 0.0))
    np.testing.assert_array_equal(c0, color)
    np.testing.assert_array_equal(d0, depth)
    c1, d1 = images.undistort(color, depth, cam, (0.3, 0.0, 0.0, 0.0, 0.0))
    assert d1[24, 32] == depth[24, 32]
    assert d1[24, 0] == 0  # barrel distortion: the corner's source lies outside the image
    assert 0 < d1[24, 5] < 5


def _checker_seen_by(cam: Camera, plane_z: float, camera_x: float) -> np.ndarray:  # [H, W, 3] uint8
    """A camera `camera_x` metres right of the origin looking at a 20 cm checkerboard on z = plane_z."""
    v, u = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float64)
    x = (u - cam.cx) / cam.fx * plane_z + camera_x
    y = (v - cam.cy) / cam.fy * plane_z
    bright = (np.floor(x / 0.2) + np.floor(y / 0.2)) % 2 == 1
    return np.repeat(np.where(bright, 220, 30)[..., None], 3, axis=-1).astype(np.uint8)


def test_colour_registration_moves_colour_into_the_depth_camera():
    """A checkerboard seen by a wider colour camera 3 cm to the right, registered to the depth camera,
    matches the checkerboard the depth camera sees itself."""
    depth_cam = Camera(60.0, 60.0, 39.5, 29.5, 80, 60)
    color_cam = Camera(52.0, 52.0, 40.0, 30.0, 80, 60)
    depth_to_color = np.eye(4)
    depth_to_color[0, 3] = -0.03  # the colour camera sits at x = +3 cm in depth-camera coordinates
    registration = images.ColorRegistration(color_cam, depth_to_color)
    depth = np.full((60, 80), 1.2, dtype=np.float32)
    expected = _checker_seen_by(depth_cam, 1.2, 0.0)
    unregistered = _checker_seen_by(color_cam, 1.2, 0.03)
    registered = images.register_color_to_depth(unregistered, depth, depth_cam, registration)

    def wrong(image: np.ndarray) -> float:  # fraction of pixels more than half the contrast off
        return float(np.mean(np.abs(image.astype(np.int64) - expected) > 95))

    assert wrong(unregistered) > 0.4
    assert wrong(registered) < 0.07  # measured 0.053: bilinear blends on the squares' edges
    # Pixels without depth take the frame's median depth, here the plane's: the same answer.
    holes = depth.copy()
    holes[10:20, 10:30] = 0.0
    np.testing.assert_array_equal(
        images.register_color_to_depth(unregistered, holes, depth_cam, registration), registered
    )
    same = images.ColorRegistration(depth_cam, np.eye(4))
    np.testing.assert_array_equal(images.register_color_to_depth(expected, depth, depth_cam, same), expected)
    # No depth at all: points at infinity, only the intrinsics matter (the baseline shifts nothing).
    at_infinity = images.register_color_to_depth(
        _checker_seen_by(color_cam, 1.2, 0.0), np.zeros_like(depth), depth_cam, registration
    )
    assert wrong(at_infinity) < 0.07


def test_sevenscenes_registers_colour_unless_told_not_to(tmp_path):
    seven = tmp_path / "seq-01"
    ramp = np.broadcast_to(np.linspace(0, 255, 640)[None, :, None], (480, 640, 3))  # grey level = column
    for i in range(2):
        write_color(seven / f"frame-{i:06d}.color.png", np.round(ramp))
        write_u16(seven / f"frame-{i:06d}.depth.png", np.full((480, 640), 1500))
    from slam.data.sevenscenes import DEPTH_TO_COLOR, open_sevenscenes

    quantum = 639 / 255 / 2  # half a step of the 8-bit ramp, in columns
    unregistered = open_sevenscenes(seven, register_color=False).frame(1).color[0, 240].numpy() * 639
    np.testing.assert_allclose(unregistered, np.arange(640), atol=quantum + 1e-3)
    # The colour camera is wider (525 vs 585 px) and 2.56 cm to the right: on a wall 1.5 m away column u of
    # the depth camera (row 240) is column `seen` of the colour camera.
    registered = open_sequence(seven, format="7scenes").frame(1).color[0, 240].numpy() * 639
    columns = np.arange(640)
    points = np.stack([(columns - 320) / 585 * 1.5, np.zeros(640), np.full(640, 1.5), np.ones(640)])
    in_color = DEPTH_TO_COLOR @ points
    seen = in_color[0] / in_color[2] * 525 + 320
    assert seen[0] > 15 and seen[-1] < 605  # 19 and 38 columns of misregistration at the borders
    np.testing.assert_allclose(registered[5:-5], seen[5:-5], atol=2 * quantum)  # staircase, resampled
    override = tmp_path / "intrinsics.txt"
    override.write_text("585 0 320\n0 585 240\n0 0 1\n")
    assert open_sequence(seven, format="7scenes", intrinsics=override).color_registration is None


@pytest.mark.skipif(not SEVEN_SCENES.is_dir(), reason="real 7-Scenes redkitchen not present")
def test_registered_sevenscenes_colour_agrees_across_frames_under_ground_truth():
    """Warp frame 110 into frame 100 with the GT poses and depth: registration must cut the colour error."""
    from slam.data.sevenscenes import open_sevenscenes

    def photometric_error(sequence) -> float:
        a, b = sequence.frame(0), sequence.frame(1)
        cam = sequence.camera
        rows = torch.arange(cam.height, dtype=torch.float64)
        v, u = torch.meshgrid(rows, torch.arange(cam.width, dtype=torch.float64), indexing="ij")
        z = a.depth[0].double()
        x, y = (u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z
        points = torch.stack([x, y, z, torch.ones_like(z)], -1)
        in_b = points @ (torch.linalg.inv(b.pose) @ a.pose).T
        ub = in_b[..., 0] / in_b[..., 2] * cam.fx + cam.cx
        vb = in_b[..., 1] / in_b[..., 2] * cam.fy + cam.cy
        grid = torch.stack([(2 * ub + 1) / cam.width - 1, (2 * vb + 1) / cam.height - 1], -1)[None]
        warped = torch.nn.functional.grid_sample(b.color[None].double(), grid, align_corners=False)[0]
        inside = (z > 0) & (ub > 2) & (ub < cam.width - 3) & (vb > 2) & (vb < cam.height - 3)
        return float((warped - a.color.double()).abs().mean(0)[inside].mean())

    frames = slice(100, 111, 10)
    raw = photometric_error(open_sevenscenes(SEVEN_SCENES, (320, 240), frames, register_color=False))
    registered = photometric_error(open_sevenscenes(SEVEN_SCENES, (320, 240), frames))
    assert registered < 0.7 * raw  # measured 0.0241 vs 0.0437


# ---------------------------------------------------------------------------------------------- tum
def test_tum_association_poses_and_intrinsics(tmp_path, caplog):
    root = make_tum(tmp_path / "rgbd_dataset_freiburg3_fake")
    assert detect_format(root) == "tum"
    with caplog.at_level(logging.WARNING, logger="slam.data"):
        seq = open_sequence(root)
    # Frame 3 has no depth; frame 4's depth is 0.03 s away (> 0.02 s). Frame 0 (t = 0) has gt at 0.01 s.
    assert seq.frame_indices == [0, 1, 2]
    assert "2 of 5 colour images have no depth" in caplog.text
    assert seq.native_camera == Camera(535.4, 539.2, 320.1, 247.6, 640, 480) and seq.distortion is None
    f = seq.frame(2)
    assert f.timestamp == pytest.approx(0.0666)
    np.testing.assert_allclose(f.depth[0].numpy(), depth_raw(2, 640, 480, base=15000) / 5000.0, rtol=1e-6)
    # Nearest gt to t = 0.0666 is t = 0.07 (k = 6).
    np.testing.assert_allclose(f.pose[:3, 3].numpy(), [0.6, 0.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(f.pose[:3, :3].numpy(), Rotation.from_euler("z", 0.6).as_matrix(), atol=1e-5)


def test_tum_sensor_from_folder_name_and_missing_gt(tmp_path, caplog):
    root = make_tum(tmp_path / "rgbd_dataset_freiburg1_desk")
    seq = open_sequence(root)
    assert seq.native_camera.fx == 517.3 and seq.distortion is not None
    assert seq.frame(0).depth.shape == (1, 480, 640)
    plain = make_tum(tmp_path / "mydata")
    (plain / "groundtruth.txt").unlink()
    with caplog.at_level(logging.WARNING, logger="slam.data"):
        seq = open_sequence(plain)
    assert seq.native_camera.fx == 517.3 and not seq.has_poses and seq.frame(0).pose is None
    assert "assuming freiburg1" in caplog.text and "no groundtruth.txt" in caplog.text
    (plain / "override.txt").write_text("500 500 319.5 239.5 640 480\n")
    custom = open_sequence(plain, intrinsics=plain / "override.txt", resolution=(320, 240))
    assert custom.native_camera == Camera(500.0, 500.0, 319.5, 239.5, 640, 480) and custom.distortion is None
    assert custom.camera == Camera(250.0, 250.0, 159.5, 119.5, 320, 240)


# ------------------------------------------------------------------------------------------ scannet
def test_scannet_resizes_colour_and_labels_and_skips_bad_poses(tmp_path, caplog):
    root = make_scannet(tmp_path / "scene0000_00", n=4, bad_pose=2)
    assert detect_format(root) == "scannet"
    with caplog.at_level(logging.WARNING, logger="slam.data"):
        seq = open_sequence(root)
    assert seq.frame_indices == [0, 1, 3]
    assert "NaN/inf" in caplog.text and "2 (pose/2.txt)" in caplog.text
    assert seq.native_camera == Camera(5.0, 5.5, 3.5, 2.5, W, H) and seq.has_semantics
    f = seq.frame(1)
    assert f.color.shape == (3, H, W) and f.depth.shape == (1, H, W)
    np.testing.assert_allclose(f.color.numpy(), 60 / 255.0, atol=2 / 255)
    np.testing.assert_array_equal(f.semantics.numpy(), np.arange(H * W).reshape(H, W) % 5 + 1)
    np.testing.assert_allclose(f.depth[0].numpy(), depth_raw(1) / 1000.0, rtol=1e-6)
    np.testing.assert_allclose(f.pose.numpy(), pose(1), atol=1e-12)


def test_scannet_uses_colour_intrinsics_when_depth_ones_are_missing(tmp_path):
    root = make_scannet(tmp_path / "scene", n=1)
    (root / "intrinsic" / "intrinsic_depth.txt").unlink()
    # Colour: fx 10, cx 7 at 16x12 -> depth 8x6: fx 5, cx (7 + 0.5) / 2 - 0.5 = 3.25.
    assert open_sequence(root).native_camera == Camera(5.0, 5.5, 3.25, 2.25, W, H)


def test_scannet_names_frames_missing_a_depth_pose_or_colour_file(tmp_path):
    root = make_scannet(tmp_path / "a", n=3)
    (root / "depth" / "1.png").unlink()
    with pytest.raises(DatasetError, match=r"a: 1 colour frames have no depth/<i>\.png \(frames 1\)"):
        open_sequence(root)
    root = make_scannet(tmp_path / "b", n=3)
    (root / "pose" / "2.txt").unlink()
    with pytest.raises(DatasetError, match=r"b: 1 colour frames have no pose/<i>\.txt \(frames 2\)"):
        open_sequence(root)
    root = make_scannet(tmp_path / "c", n=3)
    (root / "color" / "0.jpg").unlink()
    with pytest.raises(DatasetError, match=r"c: 1 depth images have no colour frame \(frames 0\)"):
        open_sequence(root)


# ------------------------------------------------------------------------------------------- folder
def test_folder_without_depth_is_a_colour_only_sequence(tmp_path):
    root = make_folder(tmp_path / "mono", n=2)
    shutil.rmtree(root / "depth")
    assert detect_format(root) == "folder"
    seq = open_sequence(root, resolution=(4, 3))
    frame = seq.frame(1)
    assert seq.native_camera == Camera(5.0, 6.0, 3.5, 2.5, W, H)  # its size from the colour images
    assert frame.color.shape == (3, 3, 4) and frame.depth.shape == (1, 3, 4) and not frame.depth.any()
    (root / "intrinsics.txt").unlink()
    with pytest.raises(DatasetError, match="depth/ with matching file names .optional for colour-only"):
        open_sequence(root, format="folder")


def test_folder_without_poses_and_with_every_pose_form(tmp_path):
    root = make_folder(tmp_path / "mine", n=3)
    seq = open_sequence(root)
    assert (seq.format, seq.has_poses, seq.frame(0).pose, seq.depth_scale) == ("folder", False, None, 1000.0)
    assert seq.camera == Camera(5.0, 6.0, 3.5, 2.5, W, H) and seq.timestamps == pytest.approx(
        [0, 1 / 30, 2 / 30]
    )

    (root / "poses.txt").write_text("".join(" ".join(map(str, pose(i).ravel())) + "\n" for i in range(3)))
    np.testing.assert_allclose(open_sequence(root).frame(2).pose.numpy(), pose(2), atol=1e-12)
    (root / "poses.txt").write_text("".join(" ".join(map(str, pose(i)[:3].ravel())) + "\n" for i in range(3)))
    np.testing.assert_allclose(open_sequence(root).frame(1).pose.numpy(), pose(1), atol=1e-12)
    rows = []
    for i in range(3):
        q = Rotation.from_matrix(pose(i)[:3, :3]).as_quat()
        rows.append(f"{10 + i * 0.5} " + " ".join(map(str, [*pose(i)[:3, 3], *q])))
    (root / "poses.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(rows) + "\n")
    seq = open_sequence(root)
    assert seq.timestamps == [10.0, 10.5, 11.0]
    np.testing.assert_allclose(seq.frame(2).pose.numpy(), pose(2), atol=1e-9)
    (root / "poses.txt").write_text("\n".join(rows[:2]) + "\n")
    with pytest.raises(DatasetError, match=r"poses\.txt: 2 poses for 3 frames"):
        open_sequence(root)


def test_folder_intrinsics_forms_meta_and_npy(tmp_path):
    root = make_folder(tmp_path / "k", n=2, intrinsics="5 0 3.5\n0 6 2.5\n0 0 1")
    assert open_sequence(root).camera == Camera(5.0, 6.0, 3.5, 2.5, W, H)
    (root / "intrinsics.txt").unlink()
    (root / "intrinsics.json").write_text(
        json.dumps({"fx": 5, "fy": 6, "cx": 3.5, "cy": 2.5, "width": 8, "height": 6})
    )
    (root / "folder.yaml").write_text("depth_scale: 500\nfps: 10\n")
    seq = open_sequence(root)
    assert seq.camera == Camera(5.0, 6.0, 3.5, 2.5, W, H) and seq.timestamps == [0.0, 0.1]
    np.testing.assert_allclose(seq.frame(1).depth[0].numpy(), depth_raw(1) / 500.0, rtol=1e-6)
    (root / "folder.yaml").write_text("depthscale: 500\n")
    with pytest.raises(DatasetError, match=r"folder\.yaml: unknown keys \['depthscale'\]"):
        open_sequence(root)

    npy = make_folder(tmp_path / "npy", n=2, depth_kind="npy", intrinsics="5 6 3.5 2.5 8 6")
    np.testing.assert_allclose(open_sequence(npy).frame(1).depth[0].numpy(), depth_raw(1) / 1000.0, rtol=1e-6)
    (npy / "intrinsics.txt").write_text("5 6 3.5 2.5 640 480\n")
    with pytest.raises(DatasetError, match=r"intrinsics are for 640x480 images, the depth images are 8x6"):
        open_sequence(npy)


def test_folder_mismatched_names_and_natural_order(tmp_path):
    root = tmp_path / "order"
    for i in (2, 10, 1):
        write_color(root / "rgb" / f"f{i}.jpg", ramp_rgb(i))
        write_u16(root / "depth" / f"f{i}.png", depth_raw(i))
    (root / "intrinsics.txt").write_text("5 6 3.5 2.5\n")
    seq = open_sequence(root)
    assert [seq.frame(k).depth[0, 0, 0].item() for k in range(3)] == pytest.approx([5.1, 5.2, 6.0])
    (root / "depth" / "f10.png").unlink()
    with pytest.raises(DatasetError, match=r"1 files have no depth image with the same name \(f10\)"):
        open_sequence(root)


# ------------------------------------------------------------------------------------------- detect
def test_detection_and_errors(tmp_path):
    assert detect_format(make_replica(tmp_path / "r", n=1)) == "replica"
    assert detect_format(make_folder(tmp_path / "f", n=1)) == "folder"
    seven = tmp_path / "seq-01"
    write_color(seven / "frame-000000.color.png", ramp_rgb(0, 640, 480))
    write_u16(seven / "frame-000000.depth.png", depth_raw(0, 640, 480))
    np.savetxt(seven / "frame-000000.pose.txt", pose(0))
    assert detect_format(seven) == "7scenes"
    assert open_sequence(seven).native_camera == Camera(585.0, 585.0, 320.0, 240.0, 640, 480)

    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError) as info:
        open_sequence(tmp_path / "empty")
    for expected in (
        "replica",
        "traj.txt",
        "tum",
        "rgb.txt",
        "scannet",
        "pose/",
        "7scenes",
        "folder",
        "rgb/",
    ):
        assert expected in str(info.value)
    with pytest.raises(DatasetError, match="no such folder"):
        open_sequence(tmp_path / "nowhere")
    with pytest.raises(DatasetError, match="unknown dataset format 'kitti'"):
        open_sequence(tmp_path / "r", format="kitti")
    with pytest.raises(DatasetError, match="not a TUM RGB-D sequence"):
        open_sequence(tmp_path / "r", format="tum")


def test_drifted_gt_rotations_are_projected_onto_so3(tmp_path):
    """7-Scenes rotations drift ~2e-4 from orthonormal; loaded poses are exact rotations."""
    from slam.data.frames import FrameRecord, drop_unusable_poses
    from slam.metrics.trajectory import Trajectory, write_tum

    rng = np.random.default_rng(0)
    pose = np.eye(4)
    pose[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    if np.linalg.det(pose[:3, :3]) < 0:
        pose[:3, 0] *= -1
    pose[:3, 3] = [0.5, -0.2, 1.0]
    drifted = pose.copy()
    drifted[:3, :3] += 2e-4 * rng.normal(size=(3, 3))
    record = FrameRecord(0, 0.0, tmp_path / "c.png", tmp_path / "d.png", pose=drifted, pose_source="test")
    (fixed,) = drop_unusable_poses([record], tmp_path)
    rotation = fixed.pose[:3, :3]
    assert np.abs(rotation.T @ rotation - np.eye(3)).max() < 1e-12
    assert np.abs(fixed.pose - drifted).max() < 1e-3
    np.testing.assert_array_equal(fixed.pose[:3, 3], drifted[:3, 3])
    write_tum(tmp_path / "t.txt", Trajectory(np.array([0.0]), fixed.pose[None]))
