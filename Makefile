# Two entry points on a fresh machine: `make demo` and `make test`.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test install bench golden lint clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml constraints.txt
	$(BIN)/pip install -q -c constraints.txt -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/bordertwin mission

test: $(STAMP)  # two pytest workers (pytest-xdist), handed one test at a time: the slow ones start first
	$(BIN)/python -m pytest -q -n 2 --maxschedchunk 1

bench: $(STAMP)
	$(BIN)/python bench/env_step.py
	$(BIN)/python bench/record.py
	$(BIN)/python bench/camera.py --steps 100
	$(BIN)/python bench/vec_env.py

golden: $(STAMP)
	$(BIN)/python -m tests.golden.regenerate

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info
