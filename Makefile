# Two entry points (see README): `make demo` and `make test`. Each creates .venv and installs what it needs.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)
# nuscenes-devkit pins numpy < 2: it gets its own venv that sees .venv's packages (numpy 2 included) and adds the
# devkit without its pins plus the modules it imports. `RBENCORE_DEVKIT_PYTHON=.venv-devkit/bin/python make test`
# runs the devkit test in it (.ci/run does).
DEVKIT_VENV := .venv-devkit
DEVKIT_PKGS := pyquaternion==0.9.9 cachetools opencv-python-headless scikit-learn
DEVKIT_STAMP := $(DEVKIT_VENV)/.installed-$(shell echo "$(DEVKIT_PKGS)" | cat - pyproject.toml | cksum | cut -d' ' -f1)
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1
export TOKENIZERS_PARALLELISM := false
export MPLBACKEND := Agg
# Derandomized Hypothesis examples (tests/conftest.py); `make test HYPOTHESIS_PROFILE=explore` draws random ones.
HYPOTHESIS_PROFILE ?= ci
export HYPOTHESIS_PROFILE

.PHONY: setup demo eval test bench lint clean devkit-venv

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# CPU torch first: a plain `torch` requirement would pull a multi-GB CUDA build.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e ".[all,dev]"
	rm -f $(VENV)/.installed-*; touch $(STAMP)

setup: $(STAMP)

$(DEVKIT_STAMP): $(STAMP)
	test -x $(DEVKIT_VENV)/bin/python || $(PY) -m venv $(DEVKIT_VENV)
	$(DEVKIT_VENV)/bin/python -c "import pathlib, sysconfig, sys; main = sys.argv[1]; \
	  pathlib.Path(sysconfig.get_paths()['purelib'], '_rbencore_main_venv.pth').write_text( \
	  f'import site; site.addsitedir({main!r})\\n')" "$$($(BIN)/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")"
	# pip then reports the devkit's unmet pins (numpy < 2, Shapely 2.0, plotting/eval extras): expected, the
	# tables API and the geometry helpers we use import without them
	$(DEVKIT_VENV)/bin/pip install -q --no-deps nuscenes-devkit==1.2.0
	$(DEVKIT_VENV)/bin/pip install -q $(DEVKIT_PKGS)
	$(DEVKIT_VENV)/bin/python -c "from nuscenes.nuscenes import NuScenes; import numpy; print('devkit ok, numpy', numpy.__version__)"
	rm -f $(DEVKIT_VENV)/.installed-*; touch $(DEVKIT_STAMP)

devkit-venv: $(DEVKIT_STAMP)

demo: $(STAMP)
	$(BIN)/rbencore-nav demo $(ARGS)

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
	rm -rf $(VENV) $(DEVKIT_VENV) build *.egg-info
