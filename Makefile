# The commands of the Quickstart. Each creates .venv from the pinned lock when it is
# missing or older than the lock, then runs.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export TF_CPP_MIN_LOG_LEVEL ?= 2
export PYTHONUNBUFFERED := 1

.PHONY: run test test-fast venv clean

$(STAMP): requirements.lock pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --no-deps -r requirements.lock
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	$(PY) -m pip check
	@touch $(STAMP)

venv: $(STAMP)

# The embedded default: CPQ on the small walker dataset (built on first use), a budget
# of a few minutes on 2 cores. Running it again resumes (or reports) the same run.
RUN_FLAGS ?= --agent cpq --dataset mixed_walker/small --steps 5000 --eval_every 1000 \
	--eval_episodes 5 --log_every 200 --config cvae_steps=2000,critic_warmup_steps=1000 \
	--workdir runs/make_run

run: $(STAMP)
	$(PY) launch/local.py $(RUN_FLAGS)

# Two pytest-xdist workers: most tests keep one core busy (one learner update is too small
# for XLA's threads); tests that start Ray share one worker (xdist_group). TEST_WORKERS=0
# runs the suite in this one process.
TEST_WORKERS ?= 2
PYTEST := $(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadgroup

test: $(STAMP)
	$(PYTEST) --durations=15 tests

# The suite without the tests marked slow (every test that builds or reads a built dataset,
# starts a launcher, Ray or Beam, or trains for more than a few seconds): unit tests of every
# module, under 3 minutes on 2 cores. CI runs `make test`.
test-fast: $(STAMP)
	$(PYTEST) -m "not slow" tests

clean:
	rm -rf $(VENV)
