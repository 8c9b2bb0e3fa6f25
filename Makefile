# dfmp — the README's commands. `make test` sets up on its own.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup setup-lerobot test lint bench bench-paper bench-rank demo demo-vision clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	$(BIN)/pip install -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

# LeRobot datasets (dfmp dataset export/import --format lerobot). lerobot 0.4.4 pins an older torch, so it
# goes in --no-deps beside the `lerobot` extra (its dataset dependencies); torchcodec, its video decoder,
# needs FFmpeg's shared libraries (installed from Debian's packages when root and missing: the check loads them, as
# `import torchcodec` alone does not).
LEROBOT_STAMP := $(VENV)/.lerobot-installed
FFMPEG_LIBS_RE := '^lib(avcodec|avformat|avdevice|avfilter|avutil|swscale|swresample)[0-9]+$$'
$(LEROBOT_STAMP): $(STAMP)
	$(BIN)/pip install -e '.[dev,lerobot]'
	$(BIN)/pip install --no-deps 'lerobot==0.4.4'
	@if ! $(BIN)/python -c 'import torch; from torchcodec._core import ops; ops.load_core_libraries()' >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
	      $$(apt-cache search --names-only $(FFMPEG_LIBS_RE) | cut -d' ' -f1 | grep -E $(FFMPEG_LIBS_RE)); \
	  else echo "torchcodec needs FFmpeg's shared libraries (libavcodec...): install them with your package manager"; fi; fi
	touch $(LEROBOT_STAMP)

setup-lerobot: $(LEROBOT_STAMP)

test: $(STAMP) $(LEROBOT_STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP) $(LEROBOT_STAMP)
	$(BIN)/python -m dfmp.bench

bench-paper: $(STAMP)
	$(BIN)/dfmp bench paper --quick

# the studies that rank: DFMP's single-chunk ablation and continuation under latency, 50 episodes per figure,
# baselines trained for DFMP's wall time; cached under runs/paper/rank, merged into BENCHMARKS.md
bench-rank: $(STAMP)
	$(BIN)/dfmp bench paper --rank --only ablation,continuation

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
