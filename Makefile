# Every target installs what it needs, idempotently, into $(VENV).
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml | sha1sum | cut -c1-12)
JOBS ?= 2

# The launcher extras (Hydra's submitit and Ray launchers), on top of setup; a stamp of their own.
DIST_STAMP := $(VENV)/.dist-installed-$(shell cat pyproject.toml | sha1sum | cut -c1-12)

.PHONY: setup setup-distributed train test test-distributed bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	# torch first, pinned: this takes the CPU build; a bare range would download a CUDA build.
	$(PIP) install -q "torch==2.13.0"
	$(PIP) install -q -e ".[test,bench]"
	rm -f $(VENV)/.installed-* && touch $@

setup: $(STAMP)

$(DIST_STAMP): $(STAMP)
	# torch named again, pinned, so that resolving the extras never swaps it
	$(PIP) install -q "torch==2.13.0" -e ".[test,bench,slurm,ray]"
	rm -f $(VENV)/.dist-installed-* && touch $@

setup-distributed: $(DIST_STAMP)

# The README's main job: a short training run plus evaluation, on the defaults.
train: setup
	$(PY) scripts/train.py experiment=quick
	$(PY) scripts/evaluate.py outputs/quick/rpf_seed0

test: setup
	$(PY) -m pytest -q -n $(JOBS) --dist loadfile

# Sweeps through the submitit (local) and Ray (local cluster) launchers: tests/distributed, ~7 min.
test-distributed: setup-distributed
	$(PY) -m pytest -q -m distributed -p no:xdist tests/distributed

bench: setup
	$(PY) scripts/bench.py all

clean:
	rm -rf $(VENV)
