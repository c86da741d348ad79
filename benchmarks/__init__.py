"""Benchmarks of hierslam (not timed tests): the paper-table report, the SLAM targets and the renderer grid.

    python -m benchmarks.report --suite quick --out outputs/report     # REPORT.md, results.jsonl, PNG plots
    python -m benchmarks.slam_targets --out outputs/targets            # issue 4's targets, PASS/FAIL
    python benchmarks/render.py --quick                                # renderer forward/backward grid

SLAM runs go through `benchmarks.cells`: one named, resumable run per cell; a cell run by either tool into
the same folder is reused by the other.
"""
