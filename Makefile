# One command to serve, one to test; both install what they need into .venv first.
#   make serve            start the policy service (bundled tiny checkpoint) on 127.0.0.1:50051, metrics on :9464
#                         (PRECISION=float32 for float32 perception instead of int8)
#   make test             proto-stub check, lint + type check (scripts/lint.sh), the whole test suite
#                         (TEST_WORKERS=2 pytest-xdist processes, a test file's tests in one; 0 = one process)
#   make demo             serve + closed-loop simulator episodes, prints the success rate, writes a GIF
#   make libero-venv      LIBERO + the client in .venv-libero (its own venv: LIBERO pins numpy 1.26, no torch)
#   make lerobot-venv     LeRobot 0.7.1 + the client + the simulated Panda plugin in .venv-lerobot (Python 3.12)
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup serve test demo bench proto check-proto lint libero-venv lerobot-venv

setup: $(STAMP)

$(STAMP): pyproject.toml client/pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e "./client[pybullet]" -e ".[dev,train]"
	touch $(STAMP)

# perception precision of `make serve`: int8 (the vision encoder's and backbone's weights; validated in closed loop
# for the bundled checkpoint, docs/research-log.md) or float32
PRECISION ?= int8
ONNX_DIR := $(VENV)/onnx/bundled-$(PRECISION)

BUNDLED := model/checkpoints/tiny-pick-place

# serve with ONNX Runtime (the faster runtime): an export of the bundled checkpoint is made, and made again
# whenever the checkpoint's files or the model code (model/*.py, the exporter among them) change (a stale export
# would make auto fall back to torch), then `--runtime auto` takes it; with ARGS="--checkpoint DIR" auto falls
# back to torch and says so in the log
$(ONNX_DIR)/manifest.json: $(STAMP) $(BUNDLED)/model.safetensors $(BUNDLED)/config.json $(wildcard model/*.py)
	OMP_NUM_THREADS=1 $(VENV)/bin/atlasvla export-onnx --out $(ONNX_DIR) --precision $(PRECISION)

serve: setup $(ONNX_DIR)/manifest.json
	ATLASVLA_ONNX_DIR=$(ONNX_DIR) ATLASVLA_PRECISION=$(PRECISION) $(VENV)/bin/atlasvla serve $(ARGS)

# the suite in TEST_WORKERS processes (pytest-xdist; --dist loadfile: a file's tests share one process, so its
# module fixtures, e.g. one image build, run once); 2 halves the time on 2 cores, 0 runs it in this process
TEST_WORKERS ?= 2

test: setup check-proto lint
	OMP_NUM_THREADS=1 $(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile $(ARGS)

demo: setup
	$(VENV)/bin/atlasvla demo $(ARGS)

LIBERO_VENV ?= .venv-libero

libero-venv:
	PYTHON=$(PYTHON) scripts/libero_venv.sh $(LIBERO_VENV)

LEROBOT_VENV ?= .venv-lerobot

# Python 3.12 from $PYTHON312, else python3.12 on PATH, else `pyenv prefix 3.12` (LeRobot 0.7.1 needs >= 3.12)
lerobot-venv:
	scripts/lerobot_venv.sh $(LEROBOT_VENV)

bench: setup
	$(PY) benchmarks/bench_model.py
	$(PY) benchmarks/bench_service.py

proto: setup
	PYTHON=$(PY) scripts/gen_proto.sh

lint: setup
	VENV=$(VENV) scripts/lint.sh

check-proto: setup
	PYTHON=$(PY) scripts/gen_proto.sh --check
