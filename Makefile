# grbo: the two commands a new user needs are `make demo` and `make test`.
# Both create .venv and install everything on a fresh machine.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
TORCH_SPEC ?= torch==2.13.0
DEMO_OUT ?= demo_out

.PHONY: venv test test-fast demo reproduce reproduce-closed-loop bench lint clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first (a CPU build here); the package itself only asks for a range
	$(PY) -m pip install -q "$(TORCH_SPEC)" || $(PY) -m pip install -q "torch>=2.1,<3"
	$(PY) -m pip install -q -e ".[test,video]"
	touch $@

venv: $(VENV)/.installed

test: venv
	$(PY) -m pytest -q

test-fast: venv
	$(PY) -m pytest -q -m "not slow"

demo: venv
	$(VENV)/bin/grbo demo --out $(DEMO_OUT)

REAL_DATA ?= $(wildcard ../shared/data/womd)

reproduce: venv
	$(VENV)/bin/grbo reproduce --profile small --out results/reproduce --workers 2 --jobs 2 $(if $(REAL_DATA),--real-data $(REAL_DATA))

reproduce-closed-loop: venv
	$(VENV)/bin/grbo reproduce --profile closed-loop --out results/closed_loop $(if $(REAL_DATA),--real-data $(REAL_DATA))

bench: venv
	$(PY) benchmarks/run_all.py --out benchmarks/results

lint: venv
	$(PY) -m pip install -q ruff && $(VENV)/bin/ruff check grbo tests benchmarks

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache
