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
# A Ray cluster's address (or local-ray) to train the sweep's programs on; empty: this machine.
CLUSTER ?=

# Two host devices so that both CPU cores work on the seed axis (the benches; the sweep's
# --devices defaults to the same 2).
HOST_DEVICES ?= --xla_force_host_platform_device_count=2

.PHONY: install test test-slow lint sweep panels plot publish report bench bench-precision bench-gpu bench-peer deploy-demo mismatch envelopes verify-envelopes show clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev,deploy,cluster]'
	$(PY) -m pip install -q --no-deps jax2onnx==0.17.1
	touch $(STAMP)

# Two workers, one per core; a test file stays on one worker so its module fixtures compile once,
# and the files go out longest first (tests/conftest.py, LONGEST_FIRST).
test: $(STAMP)
	$(PY) -m pytest tests -n 2 --dist loadfile --no-loadscope-reorder --durations=30

# The tests marked slow, which make test skips: the quadruped under Brax's trainers and in ONNX,
# the end-to-end runs of make bench's and make bench-gpu's sections and of make deploy-demo,
# the killed cluster driver, SIGINT's stop, the scheduled variants' training, the paper-size
# sweep pinned to one core, and Brax's SAC on cart-pole (tests/conftest.py).
test-slow: $(STAMP)
	$(PY) -m pytest tests -n 2 --dist loadfile --no-loadscope-reorder -m slow

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

sweep: $(STAMP)
	$(PY) -m experiments.sweep --task $(TASK) --seeds $(SEEDS) \
		$(if $(METHODS),--methods $(METHODS)) $(if $(STEPS),--steps $(STEPS)) --out $(OUT) \
		$(if $(CLUSTER),--cluster $(CLUSTER))

# The paper-budget runs still to train, in seed groups that each fit a sitting (experiments/panels.py);
# each finished group is kept in docs/results/units. Run it again to resume.
panels: $(STAMP)
	$(PY) -m experiments.panels --out $(OUT)

plot: $(STAMP)
	$(PY) -m experiments.plot --task $(TASK) --out $(OUT)

# Copy a sweep's small result files to docs/results/$(TASK), redraw docs/images/figure4_$(TASK).png,
# then regenerate every table of numbers in README.md and docs/ from docs/results/.
publish: $(STAMP)
	$(PY) -m experiments.publish --task $(TASK) --runs $(OUT)
	$(PY) -m experiments.publish --tables-only

# docs/report.html: every claim of the paper's §6 and Appendix E beside the committed results.
report: $(STAMP)
	$(PY) -m experiments.report

bench: $(STAMP)
	XLA_FLAGS="$(HOST_DEVICES) $(XLA_FLAGS)" $(PY) -m experiments.bench

# float32 against bfloat16 products (TrainConfig.matmul_dtype), side by side: cart-pole and the
# quadrotor, one program of two seeds each, and the layer chain (docs/bench/precision.json).
bench-precision: $(STAMP)
	XLA_FLAGS="$(HOST_DEVICES) $(XLA_FLAGS)" $(PY) -m experiments.bench --only precision --out docs/bench/precision.json

# The grid on one GPU (experiments/bench_gpu.py -> docs/bench/gpu.json), on the GPU machine's
# own jax (jax 0.11 + CUDA; brax and mujoco not needed): .venv's python where there is one,
# else python3. BENCH_GPU_ARGS passes options (e.g. --smoke for the CPU smoke run).
BENCH_GPU_PY ?= $(if $(wildcard $(PY)),$(PY),python3)
bench-gpu:
	PYTHONUNBUFFERED=1 $(BENCH_GPU_PY) -m experiments.bench_gpu $(BENCH_GPU_ARGS)

# Peer SAC implementations in their own venvs, so .venv and the tests never see torch.
# torch==2.13.0 goes in first: it is the CPU build on disk here (any other pin downloads GBs).
PEER_VENV    := .venv-peer
JAXPEER_VENV := .venv-jaxpeers

$(PEER_VENV)/.installed:
	test -x $(PEER_VENV)/bin/python || $(PYTHON) -m venv $(PEER_VENV)
	$(PEER_VENV)/bin/python -m pip install -q torch==2.13.0
	$(PEER_VENV)/bin/python -m pip install -q stable-baselines3 gymnasium
	touch $@

# Our exact pins + rejax + sbx-rl; fails if an install moved jax off our pin.
$(JAXPEER_VENV)/.installed: pyproject.toml
	test -x $(JAXPEER_VENV)/bin/python || $(PYTHON) -m venv $(JAXPEER_VENV)
	$(JAXPEER_VENV)/bin/python -m pip install -q -e .
	$(JAXPEER_VENV)/bin/python -m pip install -q rejax==0.1.3 torch==2.13.0
	$(JAXPEER_VENV)/bin/python -m pip install -q sbx-rl
	$(JAXPEER_VENV)/bin/python -c "import jax; assert jax.__version__ == '0.9.2', jax.__version__"
	touch $@

bench-peer: $(STAMP) $(PEER_VENV)/.installed $(JAXPEER_VENV)/.installed
	XLA_FLAGS="$(HOST_DEVICES) $(XLA_FLAGS)" $(PY) -m experiments.bench_peer

# Continual learning on a mismatched cart-pole (plant, actor and learner processes on localhost):
# pre-trains in simulation first (resumed if already there); MINUTES of live learning.
MINUTES ?= 10
deploy-demo: $(STAMP)
	$(PY) -m experiments.deploy_demo --minutes $(MINUTES) --out $(OUT)/deploy-demo

# Issue 21 on plants the model got wrong (docs/results-mismatch.md): the safe controller alone
# over each declared range (seconds), then the training runs (about 2 h on two cores; resumable),
# published to docs/results/mismatch/ with their figures and tables.
mismatch: $(STAMP)
	$(PY) -m experiments.mismatch
	$(PY) -m experiments.mismatch --train --runs $(OUT)/mismatch --seeds $(SEEDS)
	for t in quadrotor cartpole glucose; do $(PY) -m experiments.publish --task $$t \
		--runs $(OUT)/mismatch --to docs/results/mismatch --images docs/images || exit 1; done
	$(PY) -m experiments.publish --tables-only

# Regenerate / re-verify the committed safety envelopes (offline, cvxpy + Clarabel).
envelopes: $(STAMP)
	for t in $$($(PY) -m lmi list); do $(PY) -m lmi solve $$t || exit 1; done

verify-envelopes: $(STAMP)
	for t in $$($(PY) -m lmi list); do $(PY) -m lmi verify $$t || exit 1; done

show: $(STAMP)
	for t in $$($(PY) -m lmi list); do $(PY) -m envs_mjx.show $$t || exit 1; done

clean:
	rm -rf $(VENV) $(PEER_VENV) $(JAXPEER_VENV) .pytest_cache .ruff_cache *.egg-info
