# btrl — set-up, tests, benchmarks. `make install && make test` is all a fresh machine needs.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
TORCH_VERSION ?= 2.13.0
# The CUDA build of that version for a GPU machine (PyTorch's wheel index; cu126 for older drivers).
TORCH_CUDA ?= cu128
TORCH_INDEX ?= https://download.pytorch.org/whl/$(TORCH_CUDA)
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: install system-deps test test-fast lint train preview figures bench bench-cpu bench-env bench-model bench-update bench-repr learn-check gpu-check clean

install: system-deps $(VENV)/.installed

# Debian's EGL + Mesa so MuJoCo renders headless (software on CPU machines, the GPU where there is one).
system-deps:
	@if ! ldconfig -p | grep -q libEGL.so.1 || ! ldconfig -p | grep -q libOpenGL.so.0 || \
	    ! ls /usr/lib/*/dri/swrast_dri.so >/dev/null 2>&1; then \
	  echo "installing EGL/Mesa (libegl1 libopengl0 libgl1-mesa-dri)"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq --no-install-recommends libegl1 libopengl0 libgl1-mesa-dri; \
	fi

# torch first, pinned to the tested version, so the package's range is already met and pip fetches nothing more:
# the local CPU build where there is no GPU; where nvidia-smi sees one, the same version's CUDA build (also in
# place of a CPU build already in the venv), and a clear stop if torch still cannot use the GPU.
$(VENV)/.installed: setup.cfg pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	@if nvidia-smi -L >/dev/null 2>&1; then \
	  if ! $(PY) -c "import torch, sys; sys.exit(torch.version.cuda is None)" 2>/dev/null; then \
	    $(PIP) install -q --force-reinstall torch==$(TORCH_VERSION) --index-url $(TORCH_INDEX); fi; \
	  $(PY) -c "import torch, sys; sys.exit(not torch.cuda.is_available())" || { echo "make install: nvidia-smi \
	sees a GPU but torch $$($(PY) -c 'import torch; print(torch.__version__)') cannot use it (is the driver older than \
	$(TORCH_CUDA) needs?); try: make install TORCH_CUDA=cu126" >&2; exit 1; }; \
	elif ! $(PY) -c "import torch" 2>/dev/null; then $(PIP) install -q torch==$(TORCH_VERSION); fi
	$(PIP) install -q -e ".[dev,notebooks,cluster,wandb,analysis]"
	$(PY) -m ipykernel install --sys-prefix --name python3 >/dev/null
	touch $@

# One pytest worker per core (TEST_JOBS=auto; TEST_JOBS=0 runs them in this process): the end-to-end tests train
# with one torch thread each, so two cores finish the suite in about half the time. --dist loadfile keeps a
# file's tests, and so its module fixtures (a trained smoke run, a multirun), on one worker.
TEST_JOBS ?= auto
PYTEST := $(PY) -m pytest -q -n $(TEST_JOBS) --dist loadfile

test:
	$(PYTEST) tests

test-fast:
	$(PYTEST) tests -m "not slow"

lint:
	$(PY) -m ruff check src tests benchmarks

# The README's main job: BTRL on natural-background cheetah_run with the built-in footage.
train:
	$(VENV)/bin/btrl-train $(ARGS)

preview:
	$(VENV)/bin/btrl-preview --out docs/figures/observations.png

# Every results table in README.md and docs/*.md and every figure they show, from results/ (FIGURES=<dir>
# draws the figures elsewhere; `btrl-report --check` compares the tables and the figures' stamps, drawing nothing).
FIGURES ?= docs/figures
figures:
	$(VENV)/bin/btrl-report --figures $(FIGURES)

bench: 
	$(PY) benchmarks/bench_all.py

# The experiment=cpu update (1 and 2 threads) and the phase split of a real 10k-step run (README, benchmarks).
bench-cpu:
	$(PY) benchmarks/bench_all.py --parts cpu_update run_cpu --repeats 5

# What a GPU owner needs, in one run (<= 7 min on an H100): results/gpu_check.json. DRY=1: tiny sizes on the CPU
# (<= 3 min), saved to a temporary file.
gpu-check:
	$(PY) benchmarks/gpu_check.py $(if $(DRY),--dry)

bench-env:
	$(PY) benchmarks/bench_env.py

bench-model:
	$(PY) benchmarks/bench_model.py

# The representation benchmark: linear probes of the latent state (README, measuring representations).
bench-repr:
	OMP_NUM_THREADS=1 $(PY) benchmarks/bench_repr.py $(ARGS)

learn-check:
	$(PY) benchmarks/learn_check.py

clean:
	rm -rf runs multirun outputs .pytest_cache
