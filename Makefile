# vfmpc: every target does its own set-up, so a fresh clone needs only `make demo` / `make test`.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.deps-installed
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
# cargo test/bench build the kernels without the `python` feature: no pyo3, no libpython.

.PHONY: setup build browser-deps test test-rust test-py demo serve bench clean wheel wheel-check pictures

$(PY):
	python3 -m venv $(VENV)
	$(PY) -m pip install --upgrade pip

$(STAMP): $(PY) pyproject.toml
	$(PY) -m pip install "maturin>=1.9.4,<2"
	# Runtime and dev dependencies come from pyproject.toml (one list, no copies here).
	$(PY) -c "import tomllib; d = tomllib.load(open('pyproject.toml', 'rb'))['project']; print('\n'.join(d['dependencies'] + d['optional-dependencies']['dev']))" > $(VENV)/requirements.txt
	$(PY) -m pip install -r $(VENV)/requirements.txt
	touch $(STAMP)

build: $(STAMP)
	# A per-version extension left by an older build would shadow the abi3 one on import.
	rm -f python/vfmpc/_core.cpython-*.so
	VIRTUAL_ENV=$(abspath $(VENV)) $(VENV)/bin/maturin develop --release

setup: build

test-rust:
	cargo test --release

# The browser test drives Debian's Chromium; install it once where we may (CI runs as root).
browser-deps:
	@if command -v chromium >/dev/null && command -v chromedriver >/dev/null; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium chromium-driver; \
	else echo "make: chromium and chromium-driver are missing (as root: apt-get install chromium chromium-driver); the browser test will fail" >&2; fi

test-py: build browser-deps
	$(PY) -m pytest

test: build test-rust test-py

demo: build
	$(VENV)/bin/vfmpc demo

serve: build
	$(VENV)/bin/vfmpc serve --open

# The README's pictures: the default suite with every method (seed 0, the shipped model), the
# distance per step of all of them, and visual_mpc's GIF of push00.
pictures: build
	VFMPC_THREADS=1 $(VENV)/bin/vfmpc eval --tasks default --seed 0 --quiet --json results/pictures/eval.json \
	  --gif results/pictures/gifs --plot docs/img/distance_per_step.png
	cp results/pictures/gifs/visual_mpc/push00_r0.gif docs/img/visual_mpc_push00.gif

# The abi3 wheel (one for every CPython >= 3.11), what `pip install dist/vfmpc-*.whl` takes.
wheel: $(STAMP)
	rm -f dist/vfmpc-*.whl
	VIRTUAL_ENV=$(abspath $(VENV)) $(VENV)/bin/maturin build --release --out dist

# The README's pip route: the wheel and its dependencies (torch from pip's cache) into a fresh
# venv whose PATH has no Rust, then the import and the command line.
WHEEL_VENV := dist/venv
# WHEEL_PIP_FLAGS=--no-deps: the wheel alone (a quick look where torch is not in pip's cache)
WHEEL_PIP_FLAGS ?=
wheel-check: wheel
	rm -rf $(WHEEL_VENV)
	python3 -m venv $(WHEEL_VENV)
	cd /tmp && env PATH=$(abspath $(WHEEL_VENV))/bin:/usr/bin:/bin sh -ec '\
	  if command -v cargo || command -v rustc; then echo "Rust is on PATH: this check needs a PATH without it"; exit 1; fi; \
	  pip install $(WHEEL_PIP_FLAGS) $(abspath dist)/vfmpc-*.whl; \
	  python -c "from vfmpc import CEMPlanner; print(CEMPlanner)"; \
	  vfmpc --version'

bench: build
	cargo bench
	$(PY) benches/compare_torch.py

clean:
	cargo clean
	rm -rf $(VENV) results
