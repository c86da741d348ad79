"""Monocular mode: prior alignment against the map, the SLAM loop with a simulated prior, no prior, the
ablation without correction, checkpoints, and the CLI's errors."""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import slam.data
from slam.cli import main as slam_main
from slam.config import MonoConfig, SlamConfig, override
from slam.metrics.ate import ate
from slam.mono import align_prior, placeholder_depth, scale_shift_module
from slam.priors import DepthPriorConfig, open_depth_prior
from slam.system import SlamError, SlamSystem
from tests.synth_rooms import synthetic_room

WIDTH, HEIGHT, FRAMES = 64, 48, 12
# The default mapping budget: with 12 iterations per frame the 64x48 run drifts to 12 % of its path.
FAST = {"keyframes": {"every": 2, "window": 4}}


@pytest.fixture(scope="module")
def room(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return synthetic_room(tmp_path_factory, "mono_room", FRAMES, WIDTH, HEIGHT)


@pytest.fixture(scope="module")
def sequence(room: Path) -> slam.data.Sequence:
    return slam.data.open_sequence(room)


def mono_system(sequence: slam.data.Sequence, source: str = "simulated", **mono: object) -> SlamSystem:
    changes = {
        **FAST,
        "mode": "mono",
        "semantics": {"codec": "none"},
        "mono": {**mono, "prior": {"source": source}},
    }
    config = override(SlamConfig(), changes)
    prior = open_depth_prior(config.mono.prior, sequence, seed=config.seed)
    return SlamSystem(config, sequence.camera, None, depth_prior=prior)


def sim3_ate_cm(system: SlamSystem, sequence: slam.data.Sequence) -> tuple[float, float]:
    estimate = system.trajectory().positions
    gt = sequence.gt_poses()[: len(estimate), :3, 3]
    result = ate(estimate, gt, "sim3")
    return 100.0 * result.rmse_m, result.scale


# --- alignment against the map ------------------------------------------------------------------------


def test_align_prior_recovers_the_scale_and_shift_of_the_rendered_depth() -> None:
    generator = torch.Generator().manual_seed(0)
    truth = 1.0 + 2.0 * torch.rand(1, 24, 32, generator=generator)  # the map's depth, silhouette-normalised
    silhouette = torch.ones(24, 32)
    silhouette[:4] = 0.5  # not visible: must not enter the fit
    rendered = truth * silhouette  # what the rasteriser composites
    prior = (truth - 0.3) / 1.7  # the map is 1.7 x prior + 0.3
    prior[:, :4] = 99.0  # garbage where the map does not see
    alignment = align_prior(prior, rendered, silhouette, MonoConfig(), (1.0, 0.0))
    assert alignment.fitted
    assert alignment.scale == pytest.approx(1.7, rel=1e-6) and alignment.shift == pytest.approx(0.3, abs=1e-6)
    aligned = scale_shift_module(alignment, torch.device("cpu"))(prior)
    assert torch.allclose(aligned[:, 4:], truth[:, 4:], atol=1e-5)


def test_align_prior_keeps_the_previous_values_when_too_little_is_visible() -> None:
    prior = torch.rand(1, 10, 10) + 1
    silhouette = torch.zeros(10, 10)
    silhouette[0, :5] = 1.0  # 5 visible pixels < min_fit_pixels
    alignment = align_prior(prior, prior * silhouette, silhouette, MonoConfig(), (2.5, -0.1))
    assert (alignment.scale, alignment.shift, alignment.fitted) == (2.5, -0.1, False)
    assert "only 5 usable pixels" in alignment.reason
    missing = torch.zeros(1, 2, 2)
    assert torch.equal(scale_shift_module(alignment, torch.device("cpu"))(missing), missing)  # holes stay


def test_placeholder_depth_uses_the_map_where_it_is_opaque_and_its_median_elsewhere() -> None:
    first = placeholder_depth(None, None, (2, 3), 1.5, torch.device("cpu"))
    assert torch.equal(first, torch.full((1, 2, 3), 1.5))
    silhouette = torch.tensor([[1.0, 0.8, 0.0], [1.0, 0.1, 0.0]])
    rendered = torch.tensor([[[2.0, 1.6, 0.0], [3.0, 0.4, 0.0]]])
    depth = placeholder_depth(rendered, silhouette, (2, 3), 1.5, torch.device("cpu"))
    assert torch.allclose(depth, torch.tensor([[[2.0, 2.0, 2.0], [3.0, 2.0, 2.0]]]))


# --- the SLAM loop ------------------------------------------------------------------------------------


def test_monocular_run_with_a_simulated_prior_tracks_up_to_scale(sequence: slam.data.Sequence) -> None:
    system = mono_system(sequence)
    results = [system.process(sequence.frame(i)) for i in range(len(sequence))]
    rmse_cm, scale = sim3_ate_cm(system, sequence)
    path_cm = 100.0 * np.linalg.norm(np.diff(sequence.gt_poses()[:, :3, 3], axis=0), axis=1).sum()
    assert rmse_cm < 0.1 * path_cm  # 22 cm of path
    # The map's unit is the first frame's prior: scale_0 x metres, so Sim(3) finds about 1 / scale_0.
    prior = open_depth_prior(DepthPriorConfig(source="simulated"), sequence, seed=0)
    set_scale = prior.distortion(prior.set_id(0)).scale
    assert scale == pytest.approx(1.0 / set_scale, rel=0.15)
    # Every later keyframe carries a scale and shift, fitted to the map and kept near their fit by L_reg.
    assert all(kf.scale_shift is not None and kf.prior is not None for kf in system.keyframes)
    assert all(r.mapping is not None and "prior_reg" in r.mapping.losses for r in results)
    for kf in system.keyframes[1:]:
        position = sequence.frame_indices.index(kf.frame_index)
        truth = set_scale / prior.distortion(prior.set_id(position)).scale  # map unit per prior unit
        assert kf.scale_shift.values()[0] == pytest.approx(truth, rel=0.2)
        assert torch.equal(kf.depth, kf.scale_shift(kf.prior).detach())


def test_correction_buys_accuracy_over_the_raw_prior(sequence: slam.data.Sequence) -> None:
    corrected, raw = mono_system(sequence), mono_system(sequence, correction=False)
    for i in range(len(sequence)):
        corrected.process(sequence.frame(i))
        raw.process(sequence.frame(i))
    assert all(kf.scale_shift is None for kf in raw.keyframes)
    assert sim3_ate_cm(corrected, sequence)[0] < 0.5 * sim3_ate_cm(raw, sequence)[0]


def test_monocular_run_without_a_prior_needs_no_depth(sequence: slam.data.Sequence) -> None:
    system = mono_system(sequence, source="none")
    for i in range(6):
        frame = sequence.frame(i)
        no_depth = slam.data.Frame(frame.index, frame.timestamp, frame.color, torch.zeros_like(frame.depth),
                                   None, frame.pose)  # fmt: skip
        result = system.process(no_depth)
        assert "prior_reg" not in (result.mapping.losses if result.mapping else {})
    assert all(not kf.depth_supervised and bool((kf.depth > 0).all()) for kf in system.keyframes)
    assert torch.isfinite(torch.as_tensor(system.trajectory().poses)).all()


def test_a_colour_only_folder_runs_monocular(
    room: Path, sequence: slam.data.Sequence, tmp_path: Path
) -> None:
    folder = tmp_path / "colour_only"
    (folder / "rgb").mkdir(parents=True)
    for position in range(4):
        source = room / "results" / f"frame{position:06d}.jpg"  # the Replica layout slam synth writes
        (folder / "rgb" / f"{position:04d}.jpg").write_bytes(source.read_bytes())
    camera = sequence.native_camera
    (folder / "intrinsics.txt").write_text(f"{camera.fx} {camera.fy} {camera.cx} {camera.cy}\n")
    colour_only = slam.data.open_sequence(folder)
    assert colour_only.format == "folder" and not colour_only.has_poses
    system = mono_system(colour_only, source="none")
    for i in range(len(colour_only)):
        system.process(colour_only.frame(i))
    assert system.frames_processed == 4 and np.isfinite(system.trajectory().poses).all()
    rgbd = SlamSystem(override(SlamConfig(), {"semantics": {"codec": "none"}}), colour_only.camera)
    with pytest.raises(SlamError, match="no valid pixel .colour-only data needs --mode mono"):
        rgbd.process(colour_only.frame(0))


def test_monocular_checkpoint_continues_identically(sequence: slam.data.Sequence) -> None:
    system = mono_system(sequence)
    for i in range(4):
        system.process(sequence.frame(i))
    buffer = io.BytesIO()
    torch.save(system.state_dict(), buffer)
    for i in range(4, 7):
        system.process(sequence.frame(i))
    buffer.seek(0)
    restored = mono_system(sequence)
    restored.load_state_dict(torch.load(buffer, weights_only=True))
    for i in range(4, 7):
        restored.process(sequence.frame(i))
    assert np.array_equal(system.trajectory().poses, restored.trajectory().poses)
    for ours, theirs in zip(system.keyframes, restored.keyframes, strict=True):
        assert ours.scale_shift.values() == theirs.scale_shift.values()


def test_monocular_needs_a_prior_and_rgbd_refuses_one(sequence: slam.data.Sequence) -> None:
    config = override(SlamConfig(), {"mode": "mono", "semantics": {"codec": "none"}})
    system = SlamSystem(config, sequence.camera)  # enough to restore and evaluate a map
    with pytest.raises(SlamError, match="frame 0: monocular mode needs a depth prior"):
        system.process(sequence.frame(0))
    prior = open_depth_prior(DepthPriorConfig(), sequence)
    rgbd = override(SlamConfig(), {"semantics": {"codec": "none"}})
    with pytest.raises(SlamError, match="config.mode is 'rgbd'"):
        SlamSystem(rgbd, sequence.camera, None, depth_prior=prior)


# --- CLI ------------------------------------------------------------------------------------------------


def test_slam_run_mono_writes_sim3_metrics(room: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    config = tmp_path / "fast.yaml"
    config.write_text(
        "mapping: {iterations: 6, first_frame_iterations: 30}\nsemantics: {codec: onehot}\n"
        "run: {resolution: 64x48, tree: replica_v2.json}\n"
    )
    code = slam_main([
        "run", "--data", str(room), "--config", str(config), "--frames", "0:5", "--mode", "mono",
        "--depth-prior", "simulated", "--out", str(out), "--quiet",
    ])  # fmt: skip
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["ate_alignment"] == "sim3" and metrics["ate_splatam_cm"] is None
    assert metrics["ate_scale"] > 0 and math.isfinite(metrics["ate_rmse_cm"])
    assert metrics["depth_l1_cm"] is not None and metrics["miou"] is not None
    resolved = (out / "config.yaml").read_text()
    assert "mode: mono" in resolved and "source: simulated" in resolved and "scale_min: 0.5" in resolved
    assert metrics["tree"].endswith("replica_v2.json")
    # `slam eval` recomputes them with the run's own (monocular) alignment
    assert slam_main(["eval", str(out), "--out", str(tmp_path / "again.json")]) == 0
    again = json.loads((tmp_path / "again.json").read_text())
    assert again["ate_alignment"] == "sim3" and again["ate_rmse_cm"] == pytest.approx(metrics["ate_rmse_cm"])


def test_slam_run_mono_with_a_bad_prior_folder_names_the_problem(
    room: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    priors = tmp_path / "priors"
    priors.mkdir()
    np.save(priors / "000000.npy", np.ones((HEIGHT, WIDTH), dtype=np.float32))
    code = slam_main([
        "run", "--data", str(room), "--frames", "0:3", "--mode", "mono", "--depth-prior", f"dir:{priors}",
        "--out", str(tmp_path / "run"), "--quiet", "--codec", "none",
    ])  # fmt: skip
    assert code != 0
    message = capsys.readouterr().err
    assert f"depth prior folder {priors}: no file for 2 of the 3 selected frames" in message
    assert "(dataset frame indices 1, 2)" in message
