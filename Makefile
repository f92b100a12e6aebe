# Two entry points: `make demo` runs the main job, `make test` runs the test-suite.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_OUT ?= demo_out
# `make demo`: one world (seed 0), a few minutes on 2 cores. `make demo-table`: the three-world table
# (seeds 0, 1, 2; mean and spread) in a folder of its own, about three times as long.
DEMO_SEEDS ?= 1
DEMO_TABLE_OUT ?= $(DEMO_OUT)/table
DEMO_TABLE_SEEDS ?= 3

.PHONY: demo demo-table test lint venv clean browser

# The browser tools' tests drive Debian's chromium with Playwright (its own browser download is not used).
CHROMIUM ?= /usr/bin/chromium

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# The CPU build of torch first, so that no other package pulls a CUDA one.
	$(BIN)/pip install -q "torch==2.13.0"
	$(BIN)/pip install -q -e ".[all,test]"
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/every9d demo --out $(DEMO_OUT) --seeds $(DEMO_SEEDS)

demo-table: $(STAMP)
	$(BIN)/every9d demo --out $(DEMO_TABLE_OUT) --seeds $(DEMO_TABLE_SEEDS)

browser:
	@test -x $(CHROMIUM) || { \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; \
	  else sudo apt-get update -qq && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; fi; }

# Lint (ruff: pyflakes, pycodestyle, import order, pyupgrade; formatting at 120 columns) and types (mypy on the
# packages listed in pyproject.toml) before the tests.
lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks
	$(BIN)/mypy

test: $(STAMP) browser lint
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) $(DEMO_OUT)
