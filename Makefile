# The two commands of the README. Each creates or reuses the virtual environment
# at .venv (pip + venv: torch and torchvision install from this machine's disk).
PY ?= python3
VENV := .venv
STAMP := $(VENV)/.drivefx-installed

$(STAMP): pyproject.toml examples/drivefx-plugin-example/pyproject.toml
	test -x $(VENV)/bin/python || $(PY) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q "torch==2.14.1" "torchvision==0.29.1" || $(VENV)/bin/pip install -q torch torchvision
	$(VENV)/bin/pip install -q -e ".[dev,ray]" -e examples/drivefx-plugin-example
	touch $(STAMP)

.PHONY: setup demo test lint
setup: $(STAMP)

# The main job: a small compare of the paper's four extractors (a few minutes on 2 CPU cores).
demo: $(STAMP)
	$(VENV)/bin/drivefx compare --config configs/smoke.toml --steps 256 --seeds 1 --out studies/demo

# The whole test suite (with its 25 slowest tests, to keep it well under 20 min on 2 cores).
test: $(STAMP)
	$(VENV)/bin/python -m pytest -q --durations=25

lint: $(STAMP)
	$(VENV)/bin/ruff check .
