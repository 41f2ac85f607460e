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

# The whole test suite, one torch thread per process (2-core machines oversubscribe easily).
test: setup
	OMP_NUM_THREADS=1 $(VENV)/bin/python -m pytest -p no:cacheprovider
