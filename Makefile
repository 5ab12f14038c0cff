# Two entry points: `make demo` (the whole mission end to end on procedural scenes) and `make test`.
# `make test` runs every test not marked `slow`; `make test-slow` runs those (the end-to-end demo, the held-out
# MetricNet training, the Ray executor, the roofline run); `make test-all` runs both, as CI does.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
DEMO_OUT ?= demo-out
# `pip install torch==2.13.0` takes the CPU wheel where pip finds one locally (this project's machines); on an
# ordinary Linux box PyPI's torch is a multi-GB CUDA build: `make demo TORCH_INDEX=https://download.pytorch.org/whl/cpu`
TORCH_INDEX ?=

# one pytest-xdist worker per core; each test file runs whole on one worker, so a module's shared fixture is built
# once (`make test PYTEST_PARALLEL=` runs in one process)
PYTEST_PARALLEL ?= -n auto --dist loadfile

.PHONY: demo test test-slow test-all env clean-demo reference-renderer
# --no-compile: pip skips byte-compiling the tens of thousands of .py files of torch, transformers, ray and the
# rest at install time; Python compiles each module on its first import instead (and caches it)
PIP_INSTALL := $(BIN)/pip install -q --no-compile

env: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP_INSTALL) torch==2.13.0 $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(PIP_INSTALL) -e '.[dev]'
	touch $@

demo: env
	$(BIN)/metricnet-data demo --out $(DEMO_OUT)

# the independent rasteriser the textured-rendering tests compare against (pyrender on OSMesa): best effort,
# its tests skip where it cannot be installed (no apt, not root, no network)
reference-renderer: env
	-@dpkg -s libosmesa6 >/dev/null 2>&1 || (command -v apt-get >/dev/null 2>&1 && (apt-get install -y -q libosmesa6 \
	  || (apt-get update -q && apt-get install -y -q libosmesa6))) >/dev/null 2>&1 || echo "libosmesa6 not installed: reference-renderer tests will skip"
	-@$(BIN)/python -c "import pyrender, OpenGL; assert OpenGL.__version__ >= '3.1.7'" >/dev/null 2>&1 || \
	  ($(BIN)/pip install -q pyrender && $(BIN)/pip install -q pyopengl==3.1.7) >/dev/null 2>&1 || echo "pyrender not installed: reference-renderer tests will skip"

test: env reference-renderer
	$(BIN)/python -m pytest $(PYTEST_PARALLEL) -m "not slow"

test-slow: env reference-renderer
	$(BIN)/python -m pytest $(PYTEST_PARALLEL) -m slow

test-all: env reference-renderer
	$(BIN)/python -m pytest $(PYTEST_PARALLEL)

clean-demo:
	rm -rf $(DEMO_OUT)
