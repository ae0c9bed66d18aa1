# bsdual: the two commands of the README are `make demo` and `make test`.
# Both create .venv if it is missing and install everything they need into it.
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
# The CPU build of PyTorch (about 200 MB; the one CI and laptops need). For a GPU, install the
# CUDA build yourself first, e.g. `make demo TORCH="torch"` or `$(BIN)/pip install torch`.
TORCH ?= torch==2.13.0
export PIP_DISABLE_PIP_VERSION_CHECK := 1

.PHONY: demo test lab docs venv dev drift nbtest pytest docs-check clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(BIN)/pip install -q "$(TORCH)"
	$(BIN)/pip install -q -e .
	touch $@

$(VENV)/.installed-dev: $(VENV)/.installed pyproject.toml
	$(BIN)/pip install -q -e ".[dev]"
	touch $@

venv: $(VENV)/.installed
dev: $(VENV)/.installed-dev

## The main job: the CPU demo on the embedded synthetic data.
demo: venv
	$(BIN)/bsdual demo --out runs/demo

## Every test: export drift, every notebook, pytest, the offline docs build and its browser check.
test: dev drift nbtest pytest docs-check
	@echo "make test: all checks passed"

drift: dev
	@bash tools/check_drift.sh

nbtest: dev
	OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $(BIN)/nbdev-test --n-workers 2 --timing

pytest: dev
	$(BIN)/python -m pytest -q tests

## The site in _docs/: notebooks executed (IN_TEST=1, cached in _docs_exec/), processed by nbdev, then rendered by
## Quarto (nbdev's nbdev_docs) when `quarto` is on PATH, else by the offline builder. See CONTRIBUTING.md.
docs: dev
	@if command -v quarto >/dev/null 2>&1; then $(BIN)/python tools/build_docs.py --quarto; else $(BIN)/python tools/build_docs.py; fi

## Headless Chromium opens _docs/index.html, follows every sidebar link, screenshots a figure (_docs_shots/).
docs-check: docs
	BSDUAL_DOCS_BUILT=1 $(BIN)/python -m pytest -q tests/test_docs_browser.py -rs

lab: dev
	$(BIN)/jupyter lab nbs

clean:
	rm -rf _docs _proc runs/demo
