"""benchmarks.report and benchmarks.slam_targets on tiny cells: tables, notes, plots, shared runs."""

from __future__ import annotations

import json

import pytest
from PIL import Image

from benchmarks import report, slam_targets
from benchmarks.cells import read_results

RENDER_ROWS = [
    {
        "backend": b,
        "W": 64,
        "H": 48,
        "N": 2000,
        "C": 4,
        "threads": 1,
        "fwd_ms": f,
        "fwdbwd_ms": fb,
        "peak_mib": m,
    }
    for b, f, fb, m in (("torch", 20.0, 40.0, 60.0), ("cpu", 2.0, 8.0, 1.5))
]


def cell_lines(out) -> list[dict]:
    return [r for r in read_results(out / "results.jsonl") if r["kind"] == "cell"]


def test_formatting_helpers():
    assert report.fmt(None) == "-" and report.fmt(float("nan")) == "-"
    assert report.fmt(1.2345, 2) == "1.23" and report.fmt(7) == "7"
    assert report.table(["a", "b"], [[1, "-"]]) == ["| a | b |", "|---|---|", "| 1 | - |"]
    with pytest.raises(ValueError, match="table row has 3 cells for 2 columns"):
        report.table(["a", "b"], [[1, 2, 3]])
    assert report.mean_sd([1.0, 3.0]) == "2.00 ± 1.41" and report.mean_sd([None]) == "-"


def test_codec_sizes_follow_the_map_layout_and_the_tree():
    # 8 floats of geometry and colour per Gaussian plus the embedding, float32
    assert [report.bytes_per_gaussian(d) for d in (0, 16, 101)] == [32, 96, 436]
    # balanced 5-level trees: 549 classes need 4 children per level (4**5 >= 549 > 3**5)
    assert report.balanced_dims(549) == (20, 10)
    assert report.balanced_dims(101) == (15, 10)
    tree = report.load_tree(report.trees_dir() / report.REPLICA_TREE)
    assert report.codec_dims(tree) == {"flat": 101, "onehot": 16, "binary": 10}


def test_the_report_and_the_targets_share_cells_when_their_settings_agree():
    targets = slam_targets.PLANS["issue"]
    quick, full = report.PLANS["quick"], report.PLANS["full"]
    for codec in ("flat", "onehot", "binary"):
        assert slam_targets.memory_cell(targets, codec).name == report.semantic_cell(quick, 0, codec).name
    assert slam_targets.synthetic_target_cell(targets).name == report.semantic_cell(full, 0, "onehot").name
    full_room0 = report.dataset_cell(
        report.ROOM0, "replica", full.room0_resolution, full.room0_tracking_frames, "onehot"
    )
    assert slam_targets.room0_cell(targets).name == full_room0.name == "replica-room0-600x340-0-20-onehot"


def test_a_tiny_report_with_absent_data(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("HIERSLAM_DATA", str(tmp_path / "no-data"))
    rows = tmp_path / "render.jsonl"
    rows.write_text("".join(json.dumps(r) + "\n" for r in RENDER_ROWS))
    out = tmp_path / "report"
    argv = ["--suite", "quick", "--scale", "tiny", "--out", str(out), "--only", "semantics,tracking,renderer"]
    assert report.main([*argv, "--render-json", str(rows)]) == 0
    text = (out / "REPORT.md").read_text()
    for title in (
        "## Semantics and storage",
        "## Tracking and reconstruction",
        "## Renderer",
        "## Not run here",
    ):
        assert title in text
    assert "## Runtime" not in text
    assert "resolution 64x48; backend " in text and "; 1 thread;" in text
    assert "paper mIoU % (102 cls)" in text and "paper Param MB" in text
    table = {line.split(" | ")[0].strip("| "): line.split(" | ") for line in text.splitlines() if "|" in line}
    assert [table[codec][7] for codec in ("flat", "onehot", "binary")] == ["436", "96", "72"]
    assert table["flat"][6] == "1.000"
    seven = "7scenes-redkitchen-64x48-0-3-none-unrefined"
    assert f"{seven}: skipped (dataset 7scenes-redkitchen not found" in text
    assert "replica-room0-64x48-0-3-onehot-unrefined: skipped" in text
    assert "| synthetic room | ours mono, simulated prior, scale/shift correction on |" in text
    assert "| 64x48 | 2000 | 4 | 20.0 | 40.0 | 60.0 | 2.0 | 8.0 | 1.5 | 5.00 | 40.0 |" in text
    with Image.open(out / "semantics.png") as image:
        assert image.format == "PNG" and image.size[0] > 100
    lines = read_results(out / "results.jsonl")
    assert sorted(r["cell"] for r in lines if r["kind"] == "cell") == [
        "synth-s0-64x48-3f-binary", "synth-s0-64x48-3f-flat", "synth-s0-64x48-3f-onehot",
        "synth-s0-64x48-3f-onehot-mono-corrected-unrefined",
        "synth-s0-64x48-3f-onehot-mono-uncorrected-unrefined",
    ]  # fmt: skip
    assert [r["backend"] for r in lines if r["kind"] == "render"] == ["torch", "cpu"]
    capsys.readouterr()
    runs = len(cell_lines(out))
    assert runs == 5

    # the targets reuse the report's runs (same names, same settings), and record their verdicts
    assert slam_targets.main(["--out", str(out), "--scale", "tiny", "--only", "memory", "mapping"]) == 0
    printed = capsys.readouterr().out
    document = json.loads(printed[: printed.index("\n\n")])
    assert len(cell_lines(out)) == runs
    checks = {c["quantity"]: c for c in document["targets"]}
    onehot = checks["bytes/Gaussian one-hot / flat"]
    assert onehot["measured"] == pytest.approx(96 / 436) and onehot["verdict"] == "PASS"
    assert checks["bytes/Gaussian binary / flat"]["measured"] == pytest.approx(72 / 436)
    assert checks["mapping ms/iter one-hot / flat"]["verdict"] in ("PASS", "FAIL")
    assert json.loads((out / "targets.json").read_text()) == document
    assert "| memory: bytes/Gaussian one-hot / flat | 0.220 | <= 0.35 | PASS |" in printed

    # a second invocation reuses every finished cell
    assert report.main(["--suite", "quick", "--scale", "tiny", "--out", str(out), "--only", "semantics"]) == 0
    assert len(cell_lines(out)) == runs
    assert "0 run now, 3 reused" in (out / "REPORT.md").read_text()


def test_targets_without_data_are_skipped_with_the_reason(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("HIERSLAM_DATA", str(tmp_path / "no-data"))
    assert slam_targets.main(["--out", str(tmp_path), "--scale", "tiny", "--only", "room0"]) == 0
    (check,) = json.loads((tmp_path / "targets.json").read_text())["targets"]
    assert check["target"] == "room0" and check["verdict"] == "SKIP"
    assert "replica-room0 not found" in check["detail"]


def test_mono_targets_check_and_report(tmp_path, capsys):
    argv = ["--out", str(tmp_path), "--scale", "tiny", "--only", "mono_synthetic", "mono_uncorrected"]
    assert slam_targets.main(argv) == 0
    checks = json.loads((tmp_path / "targets.json").read_text())["targets"]
    by_quantity = {(c["target"], c["quantity"]): c for c in checks}
    ate = by_quantity[("mono_synthetic", "ATE RMSE cm (Sim(3))")]
    assert ate["verdict"] in ("PASS", "FAIL") and ate["threshold"] == 3.0 and ate["measured"] >= 0
    assert "Sim(3) scale" in ate["detail"]
    assert by_quantity[("mono_synthetic", "depth L1 cm (x Sim(3) scale)")]["verdict"] == "INFO"
    versus = by_quantity[("mono_uncorrected", "ATE RMSE cm without correction vs with")]
    assert versus["comparison"] == ">" and versus["threshold"] == pytest.approx(ate["measured"])
    folders = sorted(p.name for p in (tmp_path / "cells").iterdir())
    assert folders == ["synth-s0-64x48-3f-onehot-mono-corrected", "synth-s0-64x48-3f-onehot-mono-uncorrected"]
    assert "| mono_uncorrected: PSNR dB |" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--suite", "quick", "--out", "x", "--only", "runtime,bogus"], "unknown section(s) bogus"),
        (["--suite", "quick", "--out", "x", "--render-json", "missing.jsonl"], "missing.jsonl: no such file"),
        (["--suite", "medium", "--out", "x"], "invalid choice: 'medium'"),
    ],
)
def test_bad_arguments_exit_2_naming_the_problem(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        report.parse_args(argv)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
