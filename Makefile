# occ — radar occupancy grids learned from lidar.  `make all` then `make test`.
PY      := .venv/bin/python
OCC     := .venv/bin/occ
STAMP   := .venv/.installed
export NUMBA_CACHE_DIR ?= $(CURDIR)/.numba_cache

.PHONY: setup test all bench clean real

setup: $(STAMP)

# Idempotent: the stamp is newer than pyproject.toml, so a second run installs nothing.
$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

test: setup
	$(PY) -m pytest tests

all: setup
	$(OCC) synth --out data/synth --scenes 24 --seed 0 --skip-existing

bench: setup
	@for f in bench/*.py; do echo "== $$f"; $(PY) $$f || exit 1; done

clean:
	rm -rf data/synth data/*.zarr runs results .numba_cache .pytest_cache
