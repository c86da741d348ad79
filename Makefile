# Everything installs into a local virtual environment; torch==2.13.0 (CPU build) goes in first so
# that no dependency pulls a multi-GB CUDA build.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
export OMP_NUM_THREADS ?= 1
export OMP_WAIT_POLICY ?= PASSIVE

.PHONY: demo test lint venv clean report targets

venv: $(STAMP)

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/treegen build --classes classes/replica.txt --llm replay -o outputs/demo/replica_v2.json --overwrite
	$(VENV)/bin/treegen show outputs/demo/replica_v2.json
	rm -rf outputs/demo/run
	$(VENV)/bin/slam run --tree outputs/demo/replica_v2.json --codec onehot --out outputs/demo/run

report: $(STAMP)  # the quick paper-table report (<= 20 min here): outputs/report/REPORT.md
	$(PY) -m benchmarks.report --suite quick --out outputs/report

targets: $(STAMP)  # the SLAM targets with PASS/FAIL (hours: 7-Scenes 400 frames at 320x240)
	$(PY) -m benchmarks.slam_targets --out outputs/targets

lint: $(STAMP)
	$(VENV)/bin/ruff check .

test: $(STAMP) lint
	$(PY) -m pytest -q

clean:
	rm -rf $(VENV) outputs .pytest_cache .ruff_cache
