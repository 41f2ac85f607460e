# The two commands README.md opens with. Both run the idempotent set-up first.
VENV ?= .venv
export MUJOCO_GL ?= egl
export MESA_SHADER_CACHE_DIR ?= $(CURDIR)/.cache/mesa
export HF_HUB_OFFLINE = 1

.PHONY: setup demo test
setup:
	@bash scripts/setup.sh

# The embedded default main job: Meta-World demos -> BAKU from pixels -> evaluation report.
demo: setup
	$(VENV)/bin/baku demo

# The whole test suite in 2 worker processes of one torch thread each (2-core machines oversubscribe
# easily); a test file stays on one worker, so its module fixtures are built once.
test: setup
	OMP_NUM_THREADS=1 $(VENV)/bin/python -m pytest -p no:cacheprovider -n 2 --dist loadfile
