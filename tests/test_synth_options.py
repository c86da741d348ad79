"""`slam synth` options for real-sensor benchmarks: the closed loop path, depth noise and auto exposure."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from PIL import Image

from slam import cli
from slam.synth import SynthConfig, SynthError, build_room, camera_path, loop_path, render_view, write_scene
from slam.synth.room import synth_camera
from slam.synth.sensor import add_depth_noise, exposure_curve, kinect_depth_sigma
from slam.synth.writer import DEPTH_SCALE, encode_depth


def rotation_angles(rotations: np.ndarray) -> np.ndarray:  # [N, 3, 3] -> [N - 1] degrees between neighbours
    relative = np.einsum("nji,njk->nik", rotations[:-1], rotations[1:])
    return np.degrees(np.arccos(np.clip((np.trace(relative, axis1=1, axis2=2) - 1) / 2, -1, 1)))


def seen_fraction(room, c2w_from: np.ndarray, c2w_to: np.ndarray, camera) -> float:
    """Share of the pixels seen from `c2w_from` that `c2w_to` sees too (in its image, not occluded)."""
    _, depth_from, _ = render_view(room, c2w_from, camera)
    _, depth_to, _ = render_view(room, c2w_to, camera)
    v, u = np.mgrid[0 : camera.height, 0 : camera.width]
    rays = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u, float)], -1)
    world = (rays * depth_from[..., None]).reshape(-1, 3) @ c2w_from[:3, :3].T + c2w_from[:3, 3]
    local = (world - c2w_to[:3, 3]) @ c2w_to[:3, :3]
    z = local[:, 2]
    front = z > 1e-6
    pu = np.round(camera.fx * local[:, 0] / np.where(front, z, 1) + camera.cx).astype(int)
    pv = np.round(camera.fy * local[:, 1] / np.where(front, z, 1) + camera.cy).astype(int)
    inside = front & (pu >= 0) & (pu < camera.width) & (pv >= 0) & (pv < camera.height)
    visible = np.zeros_like(inside)
    visible[inside] = np.abs(depth_to[pv[inside], pu[inside]] - z[inside]) < 0.05 * z[inside]
    return float(visible.mean())


def read_depth(path) -> np.ndarray:  # PNG -> [H, W] metres
    return np.asarray(Image.open(path), dtype=np.float64) / DEPTH_SCALE


def read_color(path) -> np.ndarray:  # JPEG -> [H, W, 3] in [0, 1]
    return np.asarray(Image.open(path), dtype=np.float64) / 255.0


# ------------------------------------------------------------------------------------------- loop path
@pytest.mark.parametrize("frames", [80, 120, 150])
def test_loop_closes_with_realistic_steps_clear_of_furniture(frames):
    room = build_room(0)
    prims = room.primitives
    for seed in (0, 7):
        poses = loop_path(frames, seed)
        assert poses.shape == (frames, 4, 4)
        rotations = poses[:, :3, :3]
        np.testing.assert_allclose(
            rotations @ np.swapaxes(rotations, 1, 2), np.broadcast_to(np.eye(3), rotations.shape), atol=1e-12
        )
        steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
        angles = rotation_angles(rotations)
        assert steps.max() <= 0.03 and angles.max() <= 5.0
        # Closed: the last pose is one ordinary step short of the first.
        closing = poses[[-1, 0]]
        assert np.linalg.norm(closing[1, :3, 3] - closing[0, :3, 3]) <= 1.05 * steps.max()
        assert rotation_angles(closing[:, :3, :3])[0] <= 1.05 * angles.max()
        # Half-way round, the camera looks the other way: it has seen the rest of the room meanwhile.
        assert poses[0, :3, 2] @ poses[frames // 2, :3, 2] < -0.8
        for position in poses[:, :3, 3]:
            local = np.einsum("pij,pi->pj", prims.rotations, position - prims.centers)
            assert not np.all(np.abs(local) < prims.sizes + 0.2, axis=1).any()  # 20 cm clearance


def test_loop_last_frame_sees_the_first_frames_content():
    room = build_room(0)
    camera = synth_camera(64, 48)
    poses = loop_path(120, 0)
    assert seen_fraction(room, poses[0], poses[-1], camera) > 0.85
    assert seen_fraction(room, poses[0], poses[-6], camera) > 0.55  # a keyframe 5 frames before the end
    assert seen_fraction(room, poses[0], poses[60], camera) < 0.1
    orbit = camera_path(120, 0)
    assert seen_fraction(room, orbit[0], orbit[-1], camera) < 0.5  # the orbit does not close


# ------------------------------------------------------------------------------------------ depth noise
def test_depth_noise_has_the_kinect_std_and_is_reproducible():
    assert kinect_depth_sigma(np.array(0.4)) == pytest.approx(0.0012)
    assert kinect_depth_sigma(np.array(2.4)) == pytest.approx(0.0012 + 0.0019 * 4.0)
    plane = np.full((200, 200), 2.4)
    noisy = add_depth_noise(plane, 1.5, seed=4, index=7)
    sigma = 1.5 * (0.0012 + 0.0019 * 4.0)
    residual = noisy - plane
    assert residual.std() == pytest.approx(sigma, rel=0.03)  # 40000 samples: ~0.4 % standard error
    assert abs(residual.mean()) < 3 * sigma / 200
    np.testing.assert_array_equal(add_depth_noise(plane, 1.5, seed=4, index=7), noisy)
    assert not np.array_equal(add_depth_noise(plane, 1.5, seed=4, index=8), noisy)
    assert not np.array_equal(add_depth_noise(plane, 1.5, seed=5, index=7), noisy)
    assert add_depth_noise(plane, 0.0, seed=4, index=7) is plane
    assert add_depth_noise(np.full((50, 50), 0.01), 100.0, seed=0, index=0).min() > 0.0


def test_written_depth_noise_follows_the_model_and_zero_noise_is_exact(tmp_path):
    config = SynthConfig(seed=2, frames=2, resolution=(80, 60), path="loop", depth_noise=2.0)
    write_scene(tmp_path / "noisy", config, progress=False)
    exact = SynthConfig(seed=2, frames=2, resolution=(80, 60), path="loop", depth_noise=0.0)
    write_scene(tmp_path / "exact", exact, progress=False)
    room, camera, poses = build_room(2), synth_camera(80, 60), loop_path(2, 2)
    standardized = []
    for i in range(2):
        _, clean, _ = render_view(room, poses[i], camera)
        noisy = read_depth(tmp_path / "noisy" / "results" / f"depth{i:06d}.png")
        assert noisy.min() > 0.0
        standardized.append((noisy - clean) / (2.0 * kinect_depth_sigma(clean)))
        exact_png = (tmp_path / "exact" / "results" / f"depth{i:06d}.png").read_bytes()
        assert exact_png == encode_depth(clean, i)
    assert np.std(standardized) == pytest.approx(1.0, abs=0.05)  # 9600 pixels; PNG steps add < 1 %
    noise = json.loads((tmp_path / "noisy" / "scene.json").read_text())["sensor"]["depth_noise"]
    assert noise["factor"] == 2.0 and "0.0019" in noise["model"]


# --------------------------------------------------------------------------------------------- exposure
def test_exposure_drifts_smoothly_within_its_range():
    gain, bias = exposure_curve(200, 0.5, seed=3)
    assert np.all(np.abs(np.log(gain)) <= 0.5 + 1e-12) and np.all(np.abs(bias) <= 0.05 + 1e-12)
    assert np.ptp(np.log(gain)) > 0.5  # the drift spans most of its range over 200 frames
    assert np.abs(np.diff(np.log(gain))).max() < 0.06 and np.abs(np.diff(bias)).max() < 0.006
    np.testing.assert_array_equal(exposure_curve(200, 0.5, seed=3)[0], gain)
    flat_gain, flat_bias = exposure_curve(5, 0.0, seed=3)
    assert flat_gain.tolist() == [1.0] * 5 and flat_bias.tolist() == [0.0] * 5


def test_recorded_exposure_gains_match_the_images(tmp_path):
    config = SynthConfig(seed=1, frames=40, resolution=(16, 12), exposure=0.8)
    write_scene(tmp_path / "scene", config, progress=False)
    meta = json.loads((tmp_path / "scene" / "scene.json").read_text())
    gain, bias = (np.array(meta["sensor"]["exposure"][k]) for k in ("gain", "bias"))
    assert meta["sensor"]["exposure"]["strength"] == 0.8 and len(gain) == len(bias) == 40
    np.testing.assert_array_equal(gain, exposure_curve(40, 0.8, seed=1)[0])
    assert np.ptp(gain) > 0.2  # the frames checked below really differ in exposure
    room, camera, poses = build_room(1), synth_camera(16, 12), camera_path(40, 1)
    for i in (0, 13, 26, 39):
        clean, _, _ = render_view(room, poses[i], camera)
        seen = read_color(tmp_path / "scene" / "results" / f"frame{i:06d}.jpg")
        unclipped = np.all((gain[i] * clean + bias[i] > 0.02) & (gain[i] * clean + bias[i] < 0.98), axis=-1)
        assert unclipped.mean() > 0.5
        ratio = (seen[unclipped] - bias[i]).mean() / clean[unclipped].mean()
        assert ratio == pytest.approx(gain[i], rel=0.01)  # ignoring the bias would miss by > 10 %


# -------------------------------------------------------------------------------------- options and CLI
def test_options_are_validated_and_described(tmp_path):
    for bad, message in (
        ({"path": "spiral"}, "unknown camera path 'spiral'; choose one of orbit, loop"),
        ({"depth_noise": -0.1}, "depth noise must be a finite number >= 0"),
        ({"exposure": float("nan")}, "exposure must be a finite number >= 0"),
        ({"exposure": float("inf")}, "exposure must be a finite number >= 0"),
    ):
        with pytest.raises(SynthError, match=message):
            SynthConfig(**bad)
    out = tmp_path / "all"
    argv = ["synth", "--out", str(out), "--frames", "3", "--resolution", "16x12", "--quiet"]
    assert cli.main([*argv, "--path", "loop", "--depth-noise", "1", "--exposure", "0.5"]) == 0
    meta = json.loads((out / "scene.json").read_text())
    assert meta["path"] == "loop" and meta["step_m"] == pytest.approx(0.02)
    assert meta["sensor"]["depth_noise"]["factor"] == 1.0 and meta["sensor"]["exposure"]["strength"] == 0.5
    Image.open(io.BytesIO((out / "results" / "frame000002.jpg").read_bytes())).verify()


def test_cli_rejects_bad_values_without_a_traceback(tmp_path, capsys):
    out = tmp_path / "bad"
    for flag, value, message in (
        ("--depth-noise", "-1", "depth noise must be a finite number >= 0 (0 = off), got -1.0"),
        ("--exposure", "nan", "exposure must be a finite number >= 0 (0 = off), got nan"),
    ):
        assert cli.main(["synth", "--out", str(out), "--quiet", flag, value]) == 2
        err = capsys.readouterr().err
        assert f"slam synth: error: {message}" in err and "Traceback" not in err
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["synth", "--out", str(out), "--path", "spiral"])
    assert exit_info.value.code == 2
    assert "invalid choice: 'spiral'" in capsys.readouterr().err
    assert not out.exists()
