"""benchmarks.cells: named SLAM runs that are reused when finished, resumed when cut short, and recorded."""

from __future__ import annotations

import json

import pytest
import yaml

from benchmarks.cells import (
    CellError,
    CellRunner,
    CellSkipped,
    SynthScene,
    dataset_cell,
    read_results,
    synthetic_cell,
    timing_breakdown,
)
from slam.runner import METRICS

TINY = SynthScene(seed=0, frames=3, resolution=(64, 48))


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """One tiny cell run once for the whole module: (runner, cell, first result)."""
    out = tmp_path_factory.mktemp("cells")
    runner = CellRunner(out, data=out / "no-data")
    cell = synthetic_cell(TINY, "onehot")
    return runner, cell, runner.run(cell)


def cell_lines(runner: CellRunner) -> list[dict]:
    return [r for r in read_results(runner.results_path) if r["kind"] == "cell"]


def test_a_run_writes_its_folder_and_one_result_line(finished):
    runner, cell, result = finished
    assert not result.reused
    assert result.folder == runner.out / "cells" / "synth-s0-64x48-3f-onehot"
    assert json.loads((result.folder / METRICS).read_text())["frames"] == 3
    assert result.metrics["codec"] == "onehot" and result.metrics["resolution"] == "64x48"
    assert (runner.out / "scenes" / TINY.name / "scene.json").is_file()
    (line,) = cell_lines(runner)
    assert line["cell"] == cell.name and line["preset"] == "synthetic"
    assert line["overrides"] == {"semantics": {"codec": "onehot"}}
    assert line["settings"]["resolution"] == "64x48"
    assert line["metrics"] == result.metrics
    for key in ("commit", "date", "machine", "threads", "backend", "elapsed_s"):
        assert key in line, key
    assert line["threads"] >= 1


def test_the_breakdown_multiplies_ms_per_iteration_by_iterations_per_frame(finished):
    _, _, result = finished
    m = result.metrics
    expected = m["mapping_ms_per_iter"] * m["mapping_iters_per_frame"] / 1000.0
    assert result.breakdown["mapping_s_per_frame"] == pytest.approx(expected)
    assert timing_breakdown({"tracking_ms_per_iter": 20.0, "tracking_iters_per_frame": 5.0}) == {
        "tracking_iters_per_frame": 5.0,
        "tracking_s_per_frame": 0.1,
        "mapping_iters_per_frame": None,
        "mapping_s_per_frame": None,
    }


def test_a_finished_cell_is_reused_not_rerun(finished):
    runner, cell, first = finished
    stamp = (first.folder / METRICS).stat().st_mtime_ns
    again = runner.run(cell)
    assert again.reused and again.metrics == first.metrics
    assert (first.folder / METRICS).stat().st_mtime_ns == stamp
    assert len(cell_lines(runner)) == 1


def test_a_cell_without_metrics_resumes_from_its_checkpoint(finished):
    runner, cell, first = finished
    (first.folder / METRICS).unlink()
    resumed = runner.run(cell)
    assert not resumed.reused
    assert resumed.metrics["frames"] == 3
    assert resumed.metrics["ate_rmse_cm"] == pytest.approx(first.metrics["ate_rmse_cm"])
    assert cell_lines(runner)[-1]["resumed"] is True


def test_a_folder_made_with_other_settings_is_an_error_naming_the_key(finished):
    runner, _, _ = finished
    changed = synthetic_cell(TINY, "onehot", overrides={"mapping": {"iterations": 7}})
    with pytest.raises(CellError, match=r"mapping\.iterations: folder 20, cell 7"):
        runner.run(changed)


def test_a_folder_from_code_without_a_config_key_is_not_reused(finished):
    runner, cell, _ = finished
    path = runner.folder(cell) / "config.yaml"
    original = path.read_text()
    config = yaml.safe_load(original)
    del config["keyframes"]["selection"]  # written before the key existed: it behaved as "best"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    try:
        with pytest.raises(CellError, match=r"keyframes\.selection: folder None, cell 'random'"):
            runner.run(cell)
    finally:
        path.write_text(original)
    assert runner.run(cell).reused


def test_absent_real_data_skips_with_the_reason(tmp_path):
    runner = CellRunner(tmp_path, data=tmp_path / "data")
    cell = dataset_cell("replica-room0", "replica", (64, 48), "0:3", "none")
    assert cell.name == "replica-room0-64x48-0-3-none"
    with pytest.raises(CellSkipped, match="dataset replica-room0 not found in .*HIERSLAM_DATA"):
        runner.run(cell)
    assert not runner.results_path.exists()


def test_cells_name_what_they_change():
    assert synthetic_cell(TINY, "flat").name == "synth-s0-64x48-3f-flat"
    scannet = SynthScene(1, 4, (160, 120), "scannet.txt")
    assert synthetic_cell(scannet, "binary", tree="scannet_v2.json", tag="scannet-tree").name == (
        "synth-scannet-s1-160x120-4f-binary-scannet-tree"
    )
    with pytest.raises(ValueError, match="exactly one of scene and dataset"):
        type(synthetic_cell(TINY, "flat"))("x", "synthetic")


def test_a_broken_results_line_names_file_and_line(tmp_path):
    path = tmp_path / "results.jsonl"
    path.write_text('{"kind": "cell"}\n{oops\n')
    with pytest.raises(CellError, match=r"results\.jsonl:2: not a JSON line"):
        read_results(path)
