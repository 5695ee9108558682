# The two set-up commands of the README. Each creates .venv when it is missing (or pyproject.toml changed).
VENV ?= .venv
PY := $(VENV)/bin/python
OUT ?= quickstart_out
export MUJOCO_GL ?= egl

.PHONY: venv quickstart test lint clean

$(VENV)/.installed: pyproject.toml
	@test -x $(PY) || python3 -c "import shutil, sys; f = shutil.disk_usage('.').free / 2**30; \
	  sys.exit(0 if f >= 8 else f'make: {f:.1f} GiB free on this disk; the virtual environment needs about 8 GiB (torch and its CUDA libraries): free some and run make again')"
	test -x $(PY) || python3 -m venv $(VENV)
	@# uv where it installs (same builds as pip: tools/uv_args.py), pip otherwise
	( $(PY) -m pip install -q uv && $(VENV)/bin/uv pip install -q --python $(PY) $$($(PY) tools/uv_args.py) -e '.[dev]' ) \
	  || ( echo "make: uv could not install the environment; pip does"; $(PY) -m pip install -q -e '.[dev]' )
	touch $@

venv: $(VENV)/.installed

quickstart: venv
	$(PY) pipelines/run.py pipelines/quickstart.toml --set out=$(OUT)

lint: venv
	$(VENV)/bin/ruff check .

test: lint
	$(VENV)/bin/pytest -q -n 2 --dist loadfile --durations=15

clean:
	rm -rf $(OUT) .pytest_cache
