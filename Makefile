# The README's commands. Everything installs from this repository's own files.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: test demo bench lint wheel-check clean

$(STAMP): pyproject.toml setup.py
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# setuptools always announces an editable install made with a meta-path finder
	# (needed here: drivers/, protocol/ and simulators/ map into mocapd.*); the notice
	# is informational, not a fault, so the README's commands do not print it.
	PYTHONWARNINGS="ignore:Editable installation" $(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

## make test: lint, then the whole test suite (well under 10 minutes on 2 cores), its
## tests shared among TEST_WORKERS processes (pytest-xdist; 1: all in one process)
TEST_WORKERS ?= 2
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q $(if $(filter-out 1,$(TEST_WORKERS)),-n $(TEST_WORKERS))

## make demo: the main job on the embedded default, no hardware needed; the 3D viewer's
## URL is printed first (open it in a browser)
demo: $(STAMP)
	$(BIN)/mocapd demo --view

## make bench: benchmarks and soaks; figures land in benchmarks/results/latest/
## (BENCH_ARGS: run_all.py's arguments, e.g. make bench BENCH_ARGS="decode fk")
BENCH_ARGS ?=
# Ctrl-C reaches make too, which reports a recipe that ends by SIGINT ("Interrupt") or
# with a failure ("Error 130") under the runner's own line. The shell survives SIGINT
# (trap :), the runner stops cleanly and exits 130, which the recipe counts as done;
# make then ends by the SIGINT it got (status 130 in the shell), with no line of its own.
bench: $(STAMP)
	@trap : INT; $(BIN)/python benchmarks/run_all.py $(BENCH_ARGS) || [ $$? -eq 130 ]

lint: $(STAMP)
	$(BIN)/ruff check .

## wheel-check: build the wheel and run it from a fresh venv (CI does this)
wheel-check: $(STAMP)
	rm -rf dist build /tmp/mocapd-wheel-venv
	$(BIN)/python -m build --wheel --outdir dist . >/dev/null
	$(PYTHON) -m venv /tmp/mocapd-wheel-venv
	/tmp/mocapd-wheel-venv/bin/python -m pip install --quiet dist/*.whl
	cd /tmp && /tmp/mocapd-wheel-venv/bin/python -P $(CURDIR)/tools/wheel_smoke.py

clean:
	rm -rf $(VENV) dist build *.egg-info
