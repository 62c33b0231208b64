# autosafe-jax: every target installs what it needs into .venv on first use.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

TASK    ?= cartpole
SEEDS   ?= 5
METHODS ?=
STEPS   ?=
OUT     ?= runs

# Two host devices so that both CPU cores work on the seed axis (sweep and bench only).
HOST_DEVICES ?= --xla_force_host_platform_device_count=2

.PHONY: install test lint sweep plot bench envelopes verify-envelopes show clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest tests

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

sweep: $(STAMP)
	XLA_FLAGS="$(HOST_DEVICES) $(XLA_FLAGS)" $(PY) -m experiments.sweep --task $(TASK) --seeds $(SEEDS) \
		$(if $(METHODS),--methods $(METHODS)) $(if $(STEPS),--steps $(STEPS)) --out $(OUT)

plot: $(STAMP)
	$(PY) -m experiments.plot --task $(TASK) --out $(OUT)

bench: $(STAMP)
	XLA_FLAGS="$(HOST_DEVICES) $(XLA_FLAGS)" $(PY) -m experiments.bench

# Regenerate / re-verify the committed safety envelopes (offline, cvxpy + Clarabel).
envelopes: $(STAMP)
	for t in $$($(PY) -m lmi list); do $(PY) -m lmi solve $$t || exit 1; done

verify-envelopes: $(STAMP)
	for t in $$($(PY) -m lmi list); do $(PY) -m lmi verify $$t || exit 1; done

show: $(STAMP)
	for t in $$($(PY) -m lmi list); do $(PY) -m envs_mjx.show $$t || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache *.egg-info
