# Two entry points a new user needs: `make demo` and `make test`.
# Everything installs into .venv; torch is pinned and installed first so that no
# other package can pull a multi-GB CUDA build.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp

.PHONY: setup test test-all lint demo clean size dist tags

$(PY):
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[sim,toolchain,telemetry,cluster,dev]'
	touch $(STAMP)

setup: $(STAMP)

## make test: set up everything and run the default suite (slow runs excluded), then lint.
test: $(STAMP)
	$(PY) -m pytest -m "not slow" -q --durations=20
	$(MAKE) --no-print-directory lint

## make test-all: also the slow runs (long training / long simulations).
test-all: $(STAMP)
	$(PY) -m pytest -q

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m mypy onboard sim toolchain calibration scripts
	$(VENV)/bin/lint-imports
	$(PY) scripts/check_structure.py

## make demo: the onboard service (its own process) drives the simulated robot over the
## simulated CAN bus (TCP loopback hub), 60 s simulated, the shipped GPS-SyNC bundle, constant heading.
demo: $(STAMP)
	$(PY) -m sim.hil --seconds 60 --transport tcp --bundle models/gps-sync-flat-normal --out out/demo --prefix demo

## make size: what results/ and models/ hold, what the working tree would add there, and .git.
size:
	python3 scripts/repo_size.py

## make dist: the wheel the robot computer installs (docs/deploy.md), in dist/.
## make tags: the release tags CHANGELOG.md names (a clone without tags has none; the version
## of a build comes from them)
tags:
	$(PY) scripts/release_tags.py --create || echo "make tags: none made (no git history here?)"

dist: $(STAMP) tags
	rm -rf dist build
	$(PY) -m pip wheel --quiet --no-deps --no-build-isolation -w dist .

clean:
	rm -rf $(VENV) build dist *.egg-info .pytest_cache .mypy_cache .ruff_cache
