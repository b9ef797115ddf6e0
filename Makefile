# Every target creates .venv (idempotently) and installs the package before doing its job.
PY      ?= python3
VENV    := .venv
VPY     := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
SEEDS   ?= 40
SEED_LIST ?=
PYTEST_ARGS ?=
SWEEP_ARGS ?=

.PHONY: test test-fast eval eval-mjx train sweep sensitivity sensitivity-mjx sensitivity-car sensitivity-degradation bench clean venv

$(STAMP): pyproject.toml
	@test -x $(VPY) || $(PY) -m venv $(VENV)
	$(VPY) -m pip install -q --upgrade pip
	$(VPY) -m pip install -q -e '.[dev]'
	@touch $(STAMP)

venv: $(STAMP)

test: $(STAMP)
	$(VPY) -m pytest -q -n 2 $(PYTEST_ARGS)

test-fast: $(STAMP)
	$(VPY) -m pytest -q -n 2 -m "not slow" $(PYTEST_ARGS)

eval: $(STAMP)
	$(VPY) -m experiments eval --seeds $(SEEDS) $(if $(SEED_LIST),--seed-list $(SEED_LIST),)

# MJX experiments (sysid, slopes, track degradation, the Ackermann car): kept apart from make eval for their run time (docs/mjx.md gives measured times).
eval-mjx: $(STAMP)
	$(VPY) -m experiments eval_mjx --seeds $(SEEDS) $(if $(SEED_LIST),--seed-list $(SEED_LIST),)

# Default: the simulation study's Q x R map (experiments/sweep.py); SWEEP_ARGS passes --set options, e.g.
#   make sweep SWEEP_ARGS="--set 'axes={\"gains.gamma0\": [0.5, 1, 2]}'"
sweep: $(STAMP)
	$(VPY) -m experiments sweep --seeds $(SEEDS) $(if $(SEED_LIST),--seed-list $(SEED_LIST),) $(SWEEP_ARGS)

# The sim study's reduction against R/Q and the control period (experiments/sensitivity.py); the sim study's report links it.
sensitivity: $(STAMP)
	$(VPY) -m experiments sensitivity --seeds $(SEEDS) $(if $(SEED_LIST),--seed-list $(SEED_LIST),)

# The same for the MJX slopes (results/sensitivity_mjx_slopes; the slopes report links it)
sensitivity-mjx: $(STAMP)
	$(VPY) -m experiments sensitivity --set target=mjx_slopes --seeds $(SEEDS) $(if $(SEED_LIST),--seed-list $(SEED_LIST),)

# The analytic Ackermann car (results/sensitivity_ackermann; the paper gives no number, so no headline; its report links it)
sensitivity-car: $(STAMP)
	$(VPY) -m experiments sensitivity --set target=ackermann --seeds $(SEEDS) $(if $(SEED_LIST),--seed-list $(SEED_LIST),)

# The MJX track degradation, DNN Phi against PD (results/sensitivity_mjx_degradation; its report links it)
sensitivity-degradation: $(STAMP)
	$(VPY) -m experiments sensitivity --set target=mjx_degradation --seeds $(SEEDS) $(if $(SEED_LIST),--seed-list $(SEED_LIST),)

train: $(STAMP)
	$(VPY) -m experiments train

# MAGIC_JAX_SMALL_OPS=1: the controller's tiny products as fused elementwise code (magic_jax/small_ops.py; opt-in)
# MAGIC_JAX_CPU_DEVICES=auto: one JAX CPU device per core, closed loops sharded over them (magic_jax/__init__.py;
# opt-in; no effect on a GPU)
# MAGIC_JAX_YNN_FUSIONS=0: XLA's CPU backend keeps products and reductions out of its YNNPACK library fusions
# (magic_jax/__init__.py; opt-in; no effect on a GPU)
bench: $(STAMP)
	MAGIC_JAX_SMALL_OPS=1 MAGIC_JAX_CPU_DEVICES=auto MAGIC_JAX_YNN_FUSIONS=0 $(VPY) -m experiments bench

clean:
	rm -rf results checkpoints data .cache
