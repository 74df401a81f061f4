# dpnlab — every target sets itself up: `make train` and `make test` work on a fresh machine.
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TORCH ?= torch==2.13.0
APT_PKGS := $(shell cat .ci/apt-packages.txt 2>/dev/null)
# Headless MuJoCo rendering (cloth tasks): EGL through Mesa, unless the user chose a backend.
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= $(MUJOCO_GL)

.PHONY: install system-deps train test test-slow bench results ui lint clean

$(STAMP): pyproject.toml .ci/apt-packages.txt
	@$(MAKE) --no-print-directory system-deps
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch first, pinned: a bare `torch` requirement would pull a multi-GB CUDA build.
	$(BIN)/python -m pip install -q "$(TORCH)"
	$(BIN)/python -m pip install -q -e ".[dev,cluster]"
	# grad-cam (dpnlab gradcam) without its declared deps: they include torchvision, which would
	# replace the pinned torch, and PyPI's torchvision does not run on the CPU build. What its
	# Grad-CAM path imports (ttach, opencv-python-headless, ...) is declared in pyproject.toml.
	$(BIN)/python -m pip install -q --no-deps "grad-cam==1.5.7"
	touch $(STAMP)

install: $(STAMP)

# Debian packages for MuJoCo's offscreen rendering (Mesa EGL / OSMesa), installed only if missing.
system-deps:
	@missing=""; for p in $(APT_PKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $$missing >/dev/null \
	  || { echo "could not install$$missing: install them by hand (apt-get install$$missing)"; exit 1; }; \
	fi

# The main job: reacher 5-DOF, Dueling DPN, the paper's Table 1 with a shorter budget (a few minutes on 2 cores).
train: $(STAMP)
	$(BIN)/dpnlab train experiment=quickstart $(ARGS)
	@echo "see the runs in the MLflow UI: make ui   (or: source $(BIN)/activate && cd runs && mlflow ui)"

# The default (fast) test set; exit code 5 (no tests collected) is a failure, never a pass.
# In TEST_JOBS worker processes (pytest-xdist; a test file stays on one worker, so its module
# fixtures are built once): most tests wait on a dpnlab subprocess or run torch on one thread,
# so two workers keep both cores of a laptop busy. TEST_JOBS=0 runs them in this process.
TEST_JOBS ?= auto
test: $(STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_JOBS) --dist loadfile $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: failing"; exit 1; fi; exit $$rc

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow $(PYTEST_ARGS); rc=$$?; [ $$rc -ne 5 ] && exit $$rc || exit 1

bench: $(STAMP)
	@for f in bench/bench_*.py; do echo "== $$f"; $(BIN)/python $$f || exit 1; done

# Every published result (docs/results/: reports, claims, the results page; README's block)
# rebuilt from the archives committed there, in an empty temporary store (dpnlab results).
# The page's change-log lists the verdict rows changed since RESULTS_SINCE (the last claims table
# written by hand); RESULTS_SINCE= (empty) compares with the committed one (HEAD) instead.
RESULTS_SINCE ?= bcd4d25
results: $(STAMP)
	$(BIN)/dpnlab results $(if $(RESULTS_SINCE),since=$(RESULTS_SINCE)) $(ARGS)

ui: $(STAMP)
	$(BIN)/dpnlab ui

lint: $(STAMP)
	$(BIN)/python -m ruff check dpnlab tasks tests bench
	# the layering declared in pyproject.toml ([tool.importlinter]): no import runs up a layer
	$(BIN)/lint-imports

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache
