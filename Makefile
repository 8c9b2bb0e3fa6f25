# dfmp — the README's commands. `make test` sets up on its own.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup test lint bench bench-paper demo demo-vision clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	$(BIN)/pip install -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python -m dfmp.bench

bench-paper: $(STAMP)
	$(BIN)/dfmp bench paper --quick

# collect 100 scripted pick_place episodes (sim UR5, lock-step), train a small DFMP on CPU,
# evaluate 50 episodes; prints a report and writes runs/demo/report.json
demo: $(STAMP)
	$(BIN)/dfmp demo --out runs/demo

# the same with cameras: front + wrist at 64x64, a camera DFMP trained on cameras + proprioception only
# (no object state), 50 lock-step episodes, then live sim episodes; writes runs/demo-vision/report.json
demo-vision: $(STAMP)
	$(BIN)/dfmp demo --vision --out runs/demo-vision

clean:
	rm -rf $(VENV) build *.egg-info
