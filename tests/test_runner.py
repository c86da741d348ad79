"""Config files and presets of `slam run`: the `run:` section, the shipped presets, resolved configs."""

from __future__ import annotations

from pathlib import Path

import pytest

from slam.config import SPEEDS, ConfigError, SlamConfig, override
from slam.data import DatasetError
from slam.resources import configs_dir, preset_names
from slam.runner import (
    PRESET_BY_FORMAT,
    RunSettings,
    RunTiming,
    ensure_not_upsampled,
    format_summary,
    load_run_config,
    resolve_preset,
    resolve_tree,
    save_run_config,
)
from treegen.resources import trees_dir

PAPER_RESOLUTION = {
    "replica_full": (1200, 680),
    "tum_full": (640, 480),
    "scannet_full": (640, 480),
    "7scenes_full": (640, 480),
}


def test_every_dataset_has_a_cpu_and_a_full_resolution_preset() -> None:
    names = set(preset_names())
    for dataset in PRESET_BY_FORMAT.values():
        assert {dataset, f"{dataset}_full"} <= names
    assert "synthetic" in names


@pytest.mark.parametrize("name", sorted(p.stem for p in configs_dir().glob("*.yaml")))
def test_presets_load_and_name_existing_trees(name: str) -> None:
    config, section = load_run_config(resolve_preset(name))
    settings = RunSettings.from_section(section)
    assert settings.resolution is not None
    if name in PAPER_RESOLUTION:
        assert settings.resolution == PAPER_RESOLUTION[name]
    elif name != "synthetic":
        full, full_section = load_run_config(resolve_preset(f"{name}_full"))
        full_width, full_height = RunSettings.from_section(full_section).resolution
        assert settings.resolution == (full_width // 2, full_height // 2)  # half the paper's size
        assert full.semantics.codec == config.semantics.codec
    if config.semantics.codec != "none":
        assert settings.tree.is_file()


def test_synthetic_preset_is_the_tuned_default_at_160x120() -> None:
    config, section = load_run_config(resolve_preset("synthetic"))
    assert config == SlamConfig()
    assert RunSettings.from_section(section).resolution == (160, 120)


def test_resolved_config_round_trips(tmp_path: Path) -> None:
    config, _ = load_run_config(resolve_preset("replica_full"))
    settings = RunSettings(
        data=tmp_path / "seq",
        format="replica",
        resolution=(64, 48),
        frames="0:10:2",
        tree=resolve_tree("x.json"),
    )
    save_run_config(tmp_path / "config.yaml", config, settings)
    again, section = load_run_config(tmp_path / "config.yaml")
    assert again == config
    assert RunSettings.from_section(section) == settings


def test_unknown_run_key_names_the_file_and_the_key(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("run:\n  resolutoin: 64x48\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"bad\.yaml.*run\.resolutoin"):
        load_run_config(path)


def test_bad_slam_key_names_the_file_and_the_key_path(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("mapping:\n  iterations: many\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"bad\.yaml.*mapping\.iterations"):
        load_run_config(path)


def test_unknown_preset_lists_the_shipped_ones() -> None:
    with pytest.raises(ConfigError, match="replica_full"):
        resolve_preset("replicaa")


def test_run_section_values_are_validated() -> None:
    with pytest.raises(DatasetError, match="START:END"):
        RunSettings.from_section({"frames": "a:b"})
    with pytest.raises(DatasetError, match="WIDTHxHEIGHT"):
        RunSettings.from_section({"resolution": "640"})
    with pytest.raises(ConfigError, match="run.checkpoint_every"):
        RunSettings.from_section({"checkpoint_every": 0})


def test_shipped_tree_names_resolve_into_trees_dir() -> None:
    assert resolve_tree("replica_v2.json") == trees_dir() / "replica_v2.json"


def test_presets_never_upsample() -> None:
    assert ensure_not_upsampled((600, 340), (160, 120)) == (160, 120)
    assert ensure_not_upsampled((600, 340), (1200, 680)) == (600, 340)


def test_timing_summary_uses_totals_and_the_median() -> None:
    timing = RunTiming(
        frame_seconds=[1.0, 5.0, 2.0], tracking_seconds=0.3, tracking_iterations=3, loop_seconds=6.0,
        refine_seconds=1.5, sections={"tracking_render": 0.2, "io": 0.5},
    )  # fmt: skip
    summary = timing.summary()
    assert summary["tracking_ms_per_iter"] == pytest.approx(100.0)
    assert summary["mapping_ms_per_iter"] is None
    assert summary["s_per_frame"] == 2.0
    assert summary["wall_s_per_frame"] == pytest.approx(2.0)  # concurrent frames overlap: below the sum
    assert summary["wall_s"] == pytest.approx(7.5)
    assert summary["time_s"] == {"tracking_render": 0.2, "io": 0.5, "refine": 1.5}


def test_summary_table_prints_na_for_missing_metrics() -> None:
    table = format_summary({"frames": 3, "miou": None, "psnr": 31.234})
    assert "leaf mIoU (%)" in table and "n/a" in table
    assert "31.23" in table


def test_speed_presets_trade_mapping_work_for_accuracy() -> None:
    base = load_run_config(resolve_preset("synthetic"))[0]
    speeds = {name: override(base, changes) for name, changes in SPEEDS.items()}
    assert speeds["balanced"] == base
    assert speeds["fast"].keyframes.every > base.keyframes.every
    assert speeds["fast"].mapping.final_iterations < base.mapping.final_iterations
    assert speeds["accurate"].mapping.frames == "all" and base.mapping.frames == "keyframes"
    assert speeds["accurate"].mapping.final_iterations > base.mapping.final_iterations
