# Two entry points (see README): `make demo` and `make test`. Each creates .venv and installs what it needs.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
# The locked CPU environment (docs/testing.md): every package at an exact version and hash, regenerated from the
# pyproject.toml ranges by `make lock`. `pip install -e ".[all]"` on a GPU machine still uses the ranges.
LOCK := requirements/cpu.lock
DEVKIT_LOCK := requirements/devkit.lock
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml $(LOCK) | cksum | cut -d' ' -f1)
# nuscenes-devkit pins numpy < 2: it gets its own venv that sees .venv's packages (numpy 2 included) and adds the
# devkit without its pins plus the modules it imports (requirements/devkit.in). It has no pip of its own: .venv's
# (the locked one) runs there. `RBENCORE_DEVKIT_PYTHON=.venv-devkit/bin/python make test` runs the devkit test in it
# (.ci/run does).
DEVKIT_VENV := .venv-devkit
DEVKIT_STAMP := $(DEVKIT_VENV)/.installed-$(shell cat $(DEVKIT_LOCK) $(LOCK) pyproject.toml | cksum | cut -d' ' -f1)
# `make lock`: uv in a venv of its own. The CPU torch wheel is found through find-links (default: pip's).
LOCK_VENV := .venv-lock
UV := $(LOCK_VENV)/bin/uv
UV_VERSION := 0.13.8
LOCK_FIND_LINKS ?= $(PIP_FIND_LINKS)
UV_COMPILE = $(UV) pip compile --quiet --generate-hashes --python-version 3.11 --python-platform x86_64-manylinux_2_28 \
	--custom-compile-command "make lock" $(foreach d,$(LOCK_FIND_LINKS),--find-links $(d))
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1
export TOKENIZERS_PARALLELISM := false
export MPLBACKEND := Agg
# Derandomized Hypothesis examples (tests/conftest.py); `make test HYPOTHESIS_PROFILE=explore` draws random ones.
HYPOTHESIS_PROFILE ?= ci
export HYPOTHESIS_PROFILE

.PHONY: setup demo miniature eval test bench lint clean devkit-venv lock check-lock

# Exactly the lock (CPU torch 2.13.0+cpu, pip and setuptools included), every file checked against its hash; then
# the project itself on top, resolving nothing and built with the locked setuptools (PYTHONWARNINGS drops only
# setuptools' informational "Editable installation." screen, which every flat-layout editable install prints).
# Quiet: two lines on the console (this one's start, check_lock's verdict); pip shows errors only (-qq: no warnings
# about the machine's own pip configuration), and check_lock then verifies the environment against the lock.
$(STAMP): pyproject.toml $(LOCK)
	@echo "installing .venv from $(LOCK)"
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	@$(BIN)/python -m pip install -qq --require-hashes --no-deps -r $(LOCK)
	@PYTHONWARNINGS="ignore:Editable installation" $(BIN)/python -m pip install -qq --no-deps --no-build-isolation -e .
	@$(BIN)/python scripts/check_lock.py --prune $(BIN)/python $(LOCK)
	@rm -f $(VENV)/.installed-*; touch $(STAMP)

setup: $(STAMP)

$(DEVKIT_STAMP): $(STAMP) $(DEVKIT_LOCK)
	test -x $(DEVKIT_VENV)/bin/python || $(PY) -m venv --without-pip $(DEVKIT_VENV)
	$(DEVKIT_VENV)/bin/python -c "import pathlib, sysconfig, sys; main = sys.argv[1]; \
	  pathlib.Path(sysconfig.get_paths()['purelib'], '_rbencore_main_venv.pth').write_text( \
	  f'import site; site.addsitedir({main!r})\\n')" "$$($(BIN)/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")"
	# nuscenes-devkit without its pins (numpy < 2, Shapely < 2, plotting/eval extras: the tables API and the
	# geometry helpers we use import without them) and the modules it imports, as locked; .venv's packages count
	# as installed
	$(DEVKIT_VENV)/bin/python -m pip install -q --require-hashes --no-deps -r $(DEVKIT_LOCK)
	$(DEVKIT_VENV)/bin/python -c "from nuscenes.nuscenes import NuScenes; import numpy; print('devkit ok, numpy', numpy.__version__)"
	rm -f $(DEVKIT_VENV)/.installed-*; touch $(DEVKIT_STAMP)

devkit-venv: $(DEVKIT_STAMP)

# Regenerate both locks from the pyproject.toml ranges (and requirements/*.in): newest versions within them.
# Run after changing a dependency; commit requirements/*.lock. Needs PyPI and the CPU torch wheel's find-links.
lock: $(UV)
	$(UV_COMPILE) pyproject.toml requirements/cpu.in --extra all --extra dev -o $(LOCK)
	$(UV_COMPILE) requirements/devkit.in -c $(LOCK) \
	  $$(sed -n 's/^\([A-Za-z0-9._-]*\)==.*/--no-emit-package \1/p' $(LOCK)) -o $(DEVKIT_LOCK).deps
	$(UV_COMPILE) --no-deps --no-header requirements/devkit-nodeps.in -o $(DEVKIT_LOCK).nodeps
	cat $(DEVKIT_LOCK).deps $(DEVKIT_LOCK).nodeps > $(DEVKIT_LOCK)
	rm -f $(DEVKIT_LOCK).deps $(DEVKIT_LOCK).nodeps

$(UV):
	test -x $(LOCK_VENV)/bin/python || $(PY) -m venv $(LOCK_VENV)
	$(LOCK_VENV)/bin/python -m pip install -q uv==$(UV_VERSION)

# `pip freeze` of .venv (and of .venv-devkit, when built) is exactly the lock(s); .ci/run checks it.
check-lock: $(STAMP)
	$(BIN)/python scripts/check_lock.py $(BIN)/python $(LOCK)
	if test -e $(DEVKIT_STAMP); then $(BIN)/python scripts/check_lock.py $(DEVKIT_VENV)/bin/python $(LOCK) $(DEVKIT_LOCK); fi

demo: $(STAMP)
	$(BIN)/rbencore-nav demo $(ARGS)

# The full driving miniature (docs/miniature.md): three training seeds, the dev split; <= 60 min on 2 cores.
miniature: $(STAMP)
	$(BIN)/rbencore-nav demo --long $(ARGS)

eval: $(STAMP)
	$(BIN)/rbencore-nav eval $(ARGS)

test: $(STAMP)
	$(BIN)/python -m pytest tests $(ARGS)

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_metrics.py
	$(BIN)/python benchmarks/bench_train.py
	$(BIN)/python benchmarks/bench_refine.py

# Style (ruff) and the package layer contract (pyproject [tool.importlinter], docs/architecture.md).
lint: $(STAMP)
	$(BIN)/ruff check rbencore_nav tests benchmarks scripts
	$(BIN)/lint-imports

clean:
	rm -rf $(VENV) $(DEVKIT_VENV) $(LOCK_VENV) build *.egg-info
