# DualTwin: `make demo` runs the system with no hardware, `make test` runs the test suite.
# Both create .venv and install what is needed the first time.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
export MUJOCO_GL ?= egl
# Python caches each module's bytecode beside it (__pycache__, ignored by git); an environment that turns
# that off (PYTHONDONTWRITEBYTECODE=1, as some containers do) makes every process of the suite and of the
# demo compile the package's 54,000 lines again: importing the stack 1.33 → 1.55 s per process.
unexport PYTHONDONTWRITEBYTECODE

.PHONY: demo test lint bench snapshot screenshot doctor clean

$(BIN)/dualtwin: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(BIN)/dualtwin

demo: $(BIN)/dualtwin
	$(BIN)/dualtwin demo --drawing demo-drawing.png

# The suite on three pytest-xdist workers, each test file on one of them (tests/conftest.py says why): on
# two cores the third fills the time the others wait (docs/architecture.md, "How make test runs the
# suite"); PYTEST_WORKERS=0 runs it in this one process.
PYTEST_WORKERS ?= 3
test: $(BIN)/dualtwin
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/python -m pytest -q -n $(PYTEST_WORKERS) --dist loadfile

lint: $(BIN)/dualtwin
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks

# Regenerates every file of benchmarks/results (each records its commit), then the README's figures.
bench: $(BIN)/dualtwin
	$(BIN)/python benchmarks/rmpflow.py
	$(BIN)/python benchmarks/safety.py
	$(BIN)/python benchmarks/twin.py
	$(BIN)/python benchmarks/loops.py
	$(BIN)/python benchmarks/haptics.py
	$(BIN)/python benchmarks/perception.py
	$(BIN)/python benchmarks/pinning.py
	$(BIN)/python benchmarks/lockstep.py
	$(BIN)/python benchmarks/faults.py
	$(BIN)/python benchmarks/link_latency.py
	$(BIN)/python benchmarks/link_flood.py --secure --duration 20 --spoof-share 0.5 --baseline
	$(BIN)/python benchmarks/console_fps.py
	$(BIN)/python benchmarks/video_feedback.py
	$(BIN)/python benchmarks/known_detector.py
	$(BIN)/python benchmarks/known_tools.py
	$(BIN)/python benchmarks/recording.py
	$(BIN)/python benchmarks/rtde_process.py
	$(BIN)/python benchmarks/readme_figures.py

snapshot: $(BIN)/dualtwin
	$(BIN)/dualtwin snapshot --out snapshot.png

# The README's console screenshot (docs/console.png): the demo drawing, seen in headless Chromium.
screenshot: $(BIN)/dualtwin
	$(BIN)/python benchmarks/console_screenshot.py --out docs/console.png

doctor: $(BIN)/dualtwin
	$(BIN)/dualtwin doctor

clean:
	rm -rf $(VENV) build src/*.egg-info .pytest_cache .ruff_cache
