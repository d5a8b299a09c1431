# Set-up and entry points. `make serve` and `make test` are the two commands in the README;
# both build .venv from requirements.lock on first use (and again when the lock changes).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
HOST   ?= 127.0.0.1
PORT   ?= 8000
PYTEST_ARGS ?=

.PHONY: serve test lint typecheck bench demo-map screenshots clean-venv

$(STAMP): requirements.lock pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# torch==2.13.0 is pinned in the lock: pip takes the CPU build from the local wheel cache
	$(BIN)/python -m pip install --quiet -r requirements.lock
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

# Serve the built-in demo map (simulated, built under models/demo on first run).
serve: $(STAMP)
	$(BIN)/credloc serve --host $(HOST) --port $(PORT)

test: $(STAMP)
	$(BIN)/python -m pytest $(PYTEST_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check app tests bench
	$(BIN)/ruff format --check app tests bench

typecheck: $(STAMP)
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python bench/localize.py

# 1280x800 screenshots of the console's pages on the demo map into docs/img/ (serve
# builds the map first if missing) and the localize page's first render; needs Debian's
# chromium (apt-get install chromium).
screenshots: $(STAMP)
	$(BIN)/python bench/console.py --map models/demo --out docs/img

demo-map: $(STAMP)
	$(BIN)/credloc simulate --preset demo models/demo

clean-venv:
	rm -rf $(VENV)
