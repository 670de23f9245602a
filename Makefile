# The README's two commands: `make demo` and `make test`. Both create .venv and install everything.
# torch: the default spec resolves to the CPU wheel available on the project machines;
# override with e.g. `make test TORCH=torch==2.5.1`, or `make test TORCH=` to skip torch.
# efficientnet-pytorch (torch-only; the public Slice-Loc backbone) comes with torch: it needs it.
PYTHON ?= python3
VENV ?= .venv
TORCH ?= torch==2.13.0
EFFNET ?= efficientnet-pytorch==0.7.1
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-$(subst /,_,$(subst =,_,$(subst <,_,$(subst >,_,$(or $(TORCH),none)))))
PYTEST_ARGS ?=

.PHONY: install demo test test-all bench clean

install: $(STAMP)

$(STAMP): pyproject.toml Makefile
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade "pip>=23"
	$(if $(TORCH),$(PY) -m pip install -q "$(TORCH)" "$(EFFNET)",@echo "TORCH empty: not installing torch")
	$(PY) -m pip install -q -e ".[test]"
	rm -f $(VENV)/.installed-*
	touch $@

demo: $(STAMP)
	$(VENV)/bin/slicecli run recipes/sample.toml --out demo_out

test: $(STAMP)
	$(PY) -m pytest -q -m "not slow" $(PYTEST_ARGS)

test-all: $(STAMP)
	$(PY) -m pytest -q $(PYTEST_ARGS)

bench: $(STAMP)
	$(PY) benchmarks/bench_osa.py

clean:
	rm -rf $(VENV) demo_out .pytest_cache
