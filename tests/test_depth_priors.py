"""Depth-prior sources of the monocular mode: image sets, config, none, simulated, dir:PATH and adapters."""

from __future__ import annotations

import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from PIL import Image

import slam.data
from slam.config import ConfigError, SlamConfig
from slam.config import from_dict as slam_from_dict
from slam.priors import (
    ADAPTER_NAMES,
    ADAPTERS,
    DepthPriorConfig,
    DepthPriorError,
    Dust3rModel,
    ImageSets,
    SimulatedDepthPrior,
    fit_scale_shift,
    open_depth_prior,
    parse_source,
)
from tests.synth_rooms import synthetic_room

WIDTH, HEIGHT, FRAMES = 32, 24, 12


@pytest.fixture(scope="module")
def room(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return synthetic_room(tmp_path_factory, "room", FRAMES, WIDTH, HEIGHT)


@pytest.fixture(scope="module")
def sequence(room: Path) -> slam.data.Sequence:
    return slam.data.open_sequence(room)


@pytest.fixture(scope="module")
def frames(sequence: slam.data.Sequence) -> list[slam.data.Frame]:
    return list(sequence)


def simulated(sequence: slam.data.Sequence, seed: int = 0, **fields: object) -> SimulatedDepthPrior:
    prior = open_depth_prior(DepthPriorConfig(source="simulated", **fields), sequence, seed=seed)
    assert isinstance(prior, SimulatedDepthPrior)
    return prior


# --- image sets ---------------------------------------------------------------------------------------


def test_image_sets_follow_the_documented_example() -> None:
    sets = ImageSets(count=27, size=4, skip=5)
    assert [sets.members(k) for k in range(len(sets))] == [
        (0, 5, 10, 15),
        (1, 6, 11, 16),
        (2, 7, 12, 17),
        (3, 8, 13, 18),
        (4, 9, 14, 19),
        (20, 22, 24, 26),
        (21, 23, 25),
    ]
    assert sets.set_id(14) == 4 and sets.members(sets.set_id(23)) == (21, 23, 25)


@pytest.mark.parametrize("size", [1, 2, 4])
@pytest.mark.parametrize("skip", [1, 3, 5])
def test_every_frame_belongs_to_exactly_one_set(size: int, skip: int) -> None:
    for count in range(1, 45):
        sets = ImageSets(count, size, skip)
        positions = sorted(p for k in range(len(sets)) for p in sets.members(k))
        assert positions == list(range(count))
        for k in range(len(sets)):
            members = sets.members(k)
            assert 1 <= len(members) <= size
            assert all(sets.set_id(p) == k for p in members)
            # equally spaced, as the paper's {i0 + delta (s - 1)}
            assert len({b - a for a, b in zip(members, members[1:], strict=False)}) <= 1


def test_image_set_positions_out_of_range_are_errors() -> None:
    sets = ImageSets(10, 4, 5)
    with pytest.raises(IndexError, match="position 10 out of range"):
        sets.set_id(10)
    with pytest.raises(IndexError, match="image set 99 out of range"):
        sets.members(99)


# --- config -------------------------------------------------------------------------------------------


def test_config_defaults_to_no_prior_and_round_trips_through_dicts() -> None:
    assert DepthPriorConfig().source == "none"
    config = DepthPriorConfig(source="dir:/data/priors", set_size=2, scale_min=0.8, checkpoint="x.pth")
    data = config.to_dict()
    assert data["source"] == "dir:/data/priors" and data["checkpoint"] == "x.pth"
    assert DepthPriorConfig.from_dict(data) == config
    assert DepthPriorConfig.from_dict({"set_skip": 3}) == DepthPriorConfig(set_skip=3)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"source": "midas"}, "unknown depth prior source 'midas'"),
        ({"source": "dir:"}, "needs a folder"),
        ({"set_size": 0}, "set_size must be >= 1"),
        ({"scale_min": 2.0, "scale_max": 1.0}, "scale_max must be >= scale_min"),
        ({"missing": 1.0}, "missing must be in \\[0, 1\\)"),
        ({"file_pattern": "frame_\\d+.npy"}, "group 1 is the frame index"),
        ({"model_resolution": 500}, "multiple of 16"),
        ({"noise": "high"}, "'noise' must be a finite number"),
        ({"sets": 4}, "unknown config key 'sets'"),
    ],
)
def test_invalid_config_values_are_config_errors_naming_the_field(data: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        DepthPriorConfig.from_dict(data)


def test_config_errors_name_the_key_path_when_nested() -> None:
    """slam.config wraps the prior's own validation errors with the key path of the nested config."""

    @dataclass(frozen=True)
    class Mono:
        prior: DepthPriorConfig = field(default_factory=DepthPriorConfig)

    with pytest.raises(ConfigError, match="prior: DepthPriorConfig.set_skip must be >= 1"):
        slam_from_dict(Mono, {"prior": {"set_skip": 0}})
    assert isinstance(SlamConfig(), SlamConfig)  # slam.config itself still imports next to slam.priors


def test_parse_source() -> None:
    assert parse_source("dir:some/where").path == "some/where"
    assert parse_source("dust3r").kind == "dust3r"
    assert parse_source("none").kind == "none"
    assert sorted(ADAPTERS) == sorted(ADAPTER_NAMES)  # every accepted adapter name has a loader


# --- none and the shared interface -------------------------------------------------------------------


def test_none_source_provides_no_depth(sequence: slam.data.Sequence, frames: list) -> None:
    prior = open_depth_prior(DepthPriorConfig(), sequence)
    assert prior.depth(0, frames[0]) is None
    assert prior.set_id(3) == 0 and prior.set_id(5) == 2  # 12 frames: one short block, skip 3


def test_a_frame_passed_at_the_wrong_position_is_an_error(sequence: slam.data.Sequence, frames: list) -> None:
    prior = simulated(sequence)
    with pytest.raises(DepthPriorError, match="position 0 \\(dataset frame 0\\) with frame 1"):
        prior.depth(0, frames[1])
    with pytest.raises(IndexError):
        prior.depth(FRAMES, frames[0])


def test_a_model_for_a_source_without_one_is_an_error(sequence: slam.data.Sequence) -> None:
    with pytest.raises(DepthPriorError, match="runs no model"):
        open_depth_prior(DepthPriorConfig(source="simulated"), sequence, model=FakeModel())


# --- simulated ----------------------------------------------------------------------------------------


def test_simulated_prior_shape_and_missing_pixels(sequence: slam.data.Sequence, frames: list) -> None:
    prior = simulated(sequence)
    depth = prior.depth(0, frames[0])
    assert depth.shape == (1, HEIGHT, WIDTH) and depth.dtype == torch.float32
    assert torch.isfinite(depth).all() and (depth >= 0).all()


def test_simulated_frames_of_one_set_share_scale_and_warp(sequence: slam.data.Sequence, frames: list) -> None:
    """Without noise and shift, prior / GT is the set's scale times its warp: the same field for every frame
    of the set, within +-warp of the scale, and different from set to set."""
    prior = simulated(sequence, seed=1, noise=0.0, shift_min=0.0, shift_max=0.0, missing=0.0)
    sets = prior.sets
    assert sets.members(0) == (0, 3, 6, 9)
    ratios = {}
    for p in range(FRAMES):
        depth, truth = prior.depth(p, frames[p])[0], frames[p].depth[0]
        valid = truth > 0
        assert torch.equal(depth > 0, valid)
        ratio = torch.where(valid, depth / truth.clamp(min=1e-6), torch.nan)
        scale = prior.distortion(sets.set_id(p)).scale
        assert ratio[valid].min() >= scale * (1 - 0.03) - 1e-5 and ratio[valid].max() <= scale * 1.03 + 1e-5
        assert ratio[valid].std() > 1e-3  # the warp is there, not a constant
        ratios[p] = ratio
    for k in range(len(sets)):
        first, *rest = sets.members(k)
        for p in rest:
            both = ~ratios[first].isnan() & ~ratios[p].isnan()
            assert torch.allclose(ratios[first][both], ratios[p][both], rtol=1e-5)
    scales = [prior.distortion(k).scale for k in range(len(sets))]
    assert min(abs(a - b) for i, a in enumerate(scales) for b in scales[i + 1 :]) > 0.01
    assert all(0.5 <= s <= 2.0 for s in scales)


def test_alignment_of_a_simulated_frame_recovers_its_set_scale_and_shift(
    sequence: slam.data.Sequence, frames: list
) -> None:
    prior = simulated(sequence, seed=2, warp=0.0)
    for p in (0, 7):
        truth = frames[p].depth
        fit = fit_scale_shift(prior.depth(p, frames[p]), truth, torch.ones(HEIGHT, WIDTH, dtype=torch.bool))
        distortion = prior.distortion(prior.set_id(p))
        assert fit.scale == pytest.approx(1 / distortion.scale, rel=0.02)
        assert fit.shift == pytest.approx(-distortion.shift, abs=0.03)


def test_simulated_prior_is_deterministic_per_seed_and_frame(
    sequence: slam.data.Sequence, frames: list
) -> None:
    first, second, other = (
        simulated(sequence, seed=7),
        simulated(sequence, seed=7),
        simulated(sequence, seed=8),
    )
    forward = [first.depth(p, frames[p]) for p in range(FRAMES)]
    backward = [second.depth(p, frames[p]) for p in reversed(range(FRAMES))][::-1]
    assert all(torch.equal(a, b) for a, b in zip(forward, backward, strict=True))
    assert not torch.equal(forward[0], other.depth(0, frames[0]))


def test_simulated_noise_and_holes_follow_the_config(sequence: slam.data.Sequence, frames: list) -> None:
    for missing, noise in ((0.05, 0.01), (0.3, 0.05)):
        prior = simulated(
            sequence, seed=3, warp=0.0, shift_min=0.0, shift_max=0.0, missing=missing, noise=noise
        )
        residuals, holes, valid_pixels = [], 0, 0
        for p in range(FRAMES):
            depth, truth = prior.depth(p, frames[p])[0], frames[p].depth[0]
            valid = truth > 0
            kept = depth > 0
            holes += int((valid & ~kept).sum())
            valid_pixels += int(valid.sum())
            scale = prior.distortion(prior.set_id(p)).scale
            residuals.append(depth[kept] / (scale * truth[kept]) - 1.0)
        assert holes / valid_pixels == pytest.approx(missing, abs=0.015)
        residual = torch.cat(residuals)
        assert residual.std().item() == pytest.approx(noise, rel=0.1)
        assert abs(residual.mean().item()) < noise / 10


def test_invalid_ground_truth_stays_missing(sequence: slam.data.Sequence, frames: list) -> None:
    prior = simulated(sequence, missing=0.0)
    depth = frames[4].depth.clone()
    depth[0, :, :10] = 0.0
    out = prior.depth(4, replace(frames[4], depth=depth))
    assert (out[0, :, :10] == 0).all() and (out[0, :, 10:] > 0).all()
    with pytest.raises(DepthPriorError, match="frame 4: the simulated depth prior needs ground-truth depth"):
        prior.depth(4, replace(frames[4], depth=torch.zeros_like(depth)))


# --- dir:PATH -----------------------------------------------------------------------------------------


def write_npy(folder: Path, maps: dict[int, np.ndarray], name: str = "{:06d}.npy") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for index, array in maps.items():
        np.save(folder / name.format(index), array)
    return folder


def write_png(folder: Path, maps: dict[int, np.ndarray], scale: float, name: str = "depth_{}.png") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for index, array in maps.items():
        Image.fromarray(np.round(array * scale).astype(np.uint16)).save(folder / name.format(index))
    return folder


def model_maps(frames: list, width: int = WIDTH, height: int = HEIGHT) -> dict[int, np.ndarray]:
    """Stand-ins for a model's output: an affine function of the GT depth, at the asked size."""
    out = {}
    for f in frames:
        truth = slam.data.images.resize_nearest(f.depth[0].numpy(), width, height)
        out[f.index] = (0.4 * truth + 0.1).astype(np.float32)
    return out


def open_dir(folder: Path, sequence: slam.data.Sequence, **fields: object):  # noqa: ANN201
    return open_depth_prior(DepthPriorConfig(source=f"dir:{folder}", **fields), sequence)


def test_dir_npy_maps_round_trip(tmp_path: Path, sequence: slam.data.Sequence, frames: list) -> None:
    maps = model_maps(frames)
    prior = open_dir(write_npy(tmp_path / "npy", maps), sequence)
    for p in (0, 5, 11):
        depth = prior.depth(p, frames[p])
        assert depth.shape == (1, HEIGHT, WIDTH) and depth.dtype == torch.float32
        assert np.array_equal(depth[0].numpy(), maps[frames[p].index])


def test_dir_png_maps_round_trip_with_their_scale(
    tmp_path: Path, sequence: slam.data.Sequence, frames: list
) -> None:
    maps = model_maps(frames)
    prior = open_dir(write_png(tmp_path / "png", maps, 5000.0), sequence, png_depth_scale=5000.0)
    depth = prior.depth(3, frames[3])[0].numpy()
    assert np.allclose(depth, maps[frames[3].index], atol=0.5 / 5000 + 1e-7)


def test_dir_maps_of_the_same_aspect_ratio_are_resized_nearest(
    tmp_path: Path, sequence: slam.data.Sequence, frames: list
) -> None:
    maps = model_maps(frames, 2 * WIDTH, 2 * HEIGHT)
    index = frames[2].index
    maps[index][1, 1] = np.nan  # lands on target pixel (0, 0): stays missing, is not blended
    prior = open_dir(write_npy(tmp_path / "big", maps), sequence)
    depth = prior.depth(2, frames[2])[0].numpy()
    expected = np.nan_to_num(maps[index][1::2, 1::2], nan=0.0)
    assert depth.shape == (HEIGHT, WIDTH) and np.array_equal(depth, expected)


def test_dir_maps_of_another_aspect_ratio_are_rejected(
    tmp_path: Path, sequence: slam.data.Sequence, frames: list
) -> None:
    maps = model_maps(frames)
    maps[frames[6].index] = np.ones((20, 20), np.float32)
    folder = write_npy(tmp_path / "square", maps)
    bad = folder / f"{frames[6].index:06d}.npy"
    with pytest.raises(DepthPriorError) as error:
        open_dir(folder, sequence)
    message = str(error.value)
    assert f"frame {frames[6].index}" in message and str(bad) in message
    assert "20x20" in message and f"{WIDTH}x{HEIGHT}" in message


def test_dir_missing_files_are_named_by_frame_index(
    tmp_path: Path, room: Path, sequence: slam.data.Sequence
) -> None:
    frames = list(sequence)
    maps = {i: m for i, m in model_maps(frames).items() if i not in (4, 9)}
    folder = write_npy(tmp_path / "gaps", maps)
    with pytest.raises(
        DepthPriorError, match="no file for 2 of the 12 selected frames \\(dataset frame indices 4, 9\\)"
    ):
        open_dir(folder, sequence)
    # with --frames 0:12:2 only the selected frames need a file, and files are found by dataset index
    even = slam.data.open_sequence(room, frames="0:12:2")
    assert even.frame_indices == [0, 2, 4, 6, 8, 10]
    with pytest.raises(DepthPriorError, match="dataset frame indices 4\\)"):
        open_dir(folder, even)
    maps[4] = model_maps([frames[4]])[4]
    prior = open_dir(write_npy(folder, maps), even)
    assert np.array_equal(prior.depth(2, even.frame(2))[0].numpy(), maps[4])


def test_dir_errors_for_a_missing_folder_and_duplicate_files(
    tmp_path: Path, sequence: slam.data.Sequence
) -> None:
    with pytest.raises(DepthPriorError, match="does not exist or is not a folder"):
        open_dir(tmp_path / "nowhere", sequence)
    folder = write_npy(tmp_path / "twice", model_maps(list(sequence)))
    np.save(folder / "frame3.npy", np.ones((HEIGHT, WIDTH), np.float32))
    with pytest.raises(DepthPriorError, match="two files for frame 3"):
        open_dir(folder, sequence)


def test_dir_invalid_values_are_missing_and_an_all_missing_map_is_an_error(
    tmp_path: Path, sequence: slam.data.Sequence, frames: list
) -> None:
    maps = model_maps(frames)
    maps[0][0, :4] = [np.nan, np.inf, -1.0, -np.inf]
    maps[1][:] = np.nan
    folder = write_npy(tmp_path / "nan", maps)
    prior = open_dir(folder, sequence)
    depth = prior.depth(0, frames[0])[0]
    assert (depth[0, :4] == 0).all() and torch.isfinite(depth).all() and (depth[0, 4:] > 0).all()
    with pytest.raises(
        DepthPriorError, match=f"frame 1: depth prior {folder / '000001.npy'} has no valid pixel"
    ):
        prior.depth(1, frames[1])


def test_dir_8_bit_pngs_are_rejected_naming_the_frame(
    tmp_path: Path, sequence: slam.data.Sequence, frames: list
) -> None:
    folder = write_png(tmp_path / "png8", model_maps(frames), 1000.0)
    Image.fromarray(np.full((HEIGHT, WIDTH), 7, np.uint8)).save(folder / "depth_5.png")
    prior = open_dir(folder, sequence)
    with pytest.raises(DepthPriorError, match="frame 5: depth image .*depth_5.png: pixel format 'L'"):
        prior.depth(5, frames[5])


def test_dir_file_pattern_is_configurable(tmp_path: Path, sequence: slam.data.Sequence, frames: list) -> None:
    folder = write_npy(tmp_path / "named", model_maps(frames), name="mast3r_v2_{:04d}.npy")
    with pytest.raises(DepthPriorError, match="no file for 12 of the 12"):
        open_dir(folder, sequence)  # two numbers per name: the default pattern matches none
    prior = open_dir(folder, sequence, file_pattern=r"mast3r_v2_(\d+)\.npy")
    assert prior.depth(0, frames[0]).shape == (1, HEIGHT, WIDTH)


# --- adapters -----------------------------------------------------------------------------------------


class FakeModel:
    """A DepthModel test double: depth = 1 + the image's mean colour, at half resolution; records calls."""

    def __init__(self) -> None:
        self.calls: list[int] = []

    def predict(self, images: list[torch.Tensor]) -> list[torch.Tensor]:
        self.calls.append(len(images))
        return [torch.full((HEIGHT // 2, WIDTH // 2), 1.0 + image.mean().item()) for image in images]


def test_an_injected_model_runs_once_per_image_set(sequence: slam.data.Sequence, frames: list) -> None:
    model = FakeModel()
    prior = open_depth_prior(DepthPriorConfig(source="dust3r"), sequence, model=model)
    for p in range(FRAMES):
        depth = prior.depth(p, frames[p])
        assert depth.shape == (1, HEIGHT, WIDTH) and depth.dtype == torch.float32
        assert torch.allclose(depth, torch.full_like(depth, 1.0 + frames[p].color.mean().item()))
    assert model.calls == [4, 4, 4]  # 12 frames, S = 4: three sets, each predicted once
    assert "dust3r" in prior.describe()


def test_a_model_returning_the_wrong_number_of_maps_is_an_error(
    sequence: slam.data.Sequence, frames: list
) -> None:
    model = FakeModel()
    model.predict = lambda images: [torch.ones(HEIGHT, WIDTH)]
    prior = open_depth_prior(DepthPriorConfig(source="dust3r"), sequence, model=model)
    with pytest.raises(DepthPriorError, match="returned 1 depth maps for the 4 frames of image set 0"):
        prior.depth(0, frames[0])


def test_dust3r_needs_a_checkpoint(tmp_path: Path, sequence: slam.data.Sequence) -> None:
    with pytest.raises(DepthPriorError, match="needs a checkpoint.*never downloaded"):
        open_depth_prior(DepthPriorConfig(source="dust3r"), sequence)
    missing = tmp_path / "DUSt3R_ViTLarge_BaseDecoder_512_dpt.pth"
    with pytest.raises(DepthPriorError, match=f"DUSt3R checkpoint {missing} does not exist"):
        open_depth_prior(DepthPriorConfig(source="dust3r", checkpoint=str(missing)), sequence)


def test_dust3r_without_its_package_is_a_clear_error(
    tmp_path: Path, sequence: slam.data.Sequence, monkeypatch: pytest.MonkeyPatch
) -> None:
    checkpoint = tmp_path / "model.pth"
    checkpoint.write_bytes(b"not a real checkpoint")
    monkeypatch.setitem(sys.modules, "dust3r", None)  # importing it now raises ImportError, installed or not
    config = DepthPriorConfig(source="dust3r", checkpoint=str(checkpoint))
    with pytest.raises(DepthPriorError, match="needs the dust3r package.*github.com/naver/dust3r.*dir:PATH"):
        open_depth_prior(config, sequence)


def fake_dust3r(log: dict) -> dict[str, SimpleNamespace]:
    """Stand-ins of the four dust3r modules Dust3rModel calls, following the package's documented usage."""
    modes = SimpleNamespace(PointCloudOptimizer="PointCloudOptimizer", PairViewer="PairViewer")

    def make_pairs(views, scene_graph, prefilter, symmetrize):  # noqa: ANN001, ANN202
        log["views"] = views
        return [(a, b) for a in views for b in views if a is not b]

    def inference(pairs, model, device, batch_size, verbose):  # noqa: ANN001, ANN202
        log["pairs"] = len(pairs)
        return {"views": [v for v, _ in pairs]}

    class Scene:
        def __init__(self, output: dict, mode: str) -> None:
            self.views = list({id(v): v for v in output["views"]}.values())
            log["mode"] = mode

        def compute_global_alignment(self, init, niter, schedule, lr):  # noqa: ANN001, ANN202
            log["niter"] = niter

        def get_depthmaps(self) -> list[torch.Tensor]:
            return [torch.full(tuple(v["true_shape"][0]), 2.0 + v["idx"]) for v in self.views]

    def global_aligner(output, device, mode):  # noqa: ANN001, ANN202
        return Scene(output, mode)

    return {
        "dust3r.image_pairs": SimpleNamespace(make_pairs=make_pairs),
        "dust3r.inference": SimpleNamespace(inference=inference),
        "dust3r.cloud_opt": SimpleNamespace(GlobalAlignerMode=modes, global_aligner=global_aligner),
    }


def test_dust3r_glue_feeds_normalised_views_and_keeps_their_depths(
    sequence: slam.data.Sequence, frames: list
) -> None:
    log: dict = {}
    model = Dust3rModel(
        torch.nn.Identity(), fake_dust3r(log), resolution=64, align_iterations=7, device="cpu"
    )
    depths = model.predict([f.color for f in frames[:3]])
    assert [v["img"].shape for v in log["views"]] == [(1, 3, 48, 64)] * 3  # 32x24 -> long side 64
    assert all(v["img"].min() >= -1 and v["img"].max() <= 1 for v in log["views"])
    assert log["pairs"] == 6 and log["mode"] == "PointCloudOptimizer" and log["niter"] == 7
    assert [float(d[0, 0]) for d in depths] == [2.0, 3.0, 4.0] and depths[0].shape == (48, 64)
    log.clear()
    (single,) = model.predict([frames[0].color])  # one view is paired with a copy of itself
    assert len(log["views"]) == 2 and log["mode"] == "PairViewer" and "niter" not in log
    assert single.shape == (48, 64)
    prior = open_depth_prior(DepthPriorConfig(source="dust3r"), sequence, model=model)
    assert prior.depth(1, frames[1]).shape == (1, HEIGHT, WIDTH)
