# Two entry points: `make demo` (the whole mission end to end on procedural scenes) and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
DEMO_OUT ?= demo-out
# `pip install torch==2.13.0` takes the CPU wheel where pip finds one locally (this project's machines); on an
# ordinary Linux box PyPI's torch is a multi-GB CUDA build: `make demo TORCH_INDEX=https://download.pytorch.org/whl/cpu`
TORCH_INDEX ?=

.PHONY: demo test env clean-demo

env: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q torch==2.13.0 $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(BIN)/pip install -q -e '.[dev]'
	touch $@

demo: env
	$(BIN)/metricnet-data demo --out $(DEMO_OUT)

test: env
	$(BIN)/python -m pytest

clean-demo:
	rm -rf $(DEMO_OUT)
