# The two fresh-machine commands are `make demo` and `make test`.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
DEVICE  := $(VENV)/.device-checked

.PHONY: demo test bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# setup.py and native.c: the optional C passes of the loader, rebuilt when they change
$(STAMP): pyproject.toml setup.py rayfarm/scene/native.c | $(BIN)/python
	$(BIN)/pip install -q -e '.[test,bench]'
	touch $(STAMP)

# The default OpenCL device must build a kernel (deploy/ensure-opencl.sh says why it may not).
$(DEVICE): $(STAMP) deploy/ensure-opencl.sh
	bash deploy/ensure-opencl.sh $(BIN)
	touch $(DEVICE)

# --overwrite: running the demo again replaces its own frames (rayfarm refuses otherwise)
demo: $(DEVICE)
	$(BIN)/rayfarm render examples/orbit.toml --workers 2 --out-root . --overwrite

test: $(DEVICE)
	$(BIN)/python -m pytest -q

bench: $(DEVICE)
	$(BIN)/python bench/run_all.py

clean:
	rm -rf $(VENV) out
