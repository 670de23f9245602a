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

# timm (Sample4Geo's backbone) needs torchvision, which does not install beside the CPU torch
# wheel: `make test-timm` builds a separate environment from the registry's standard torch build
# (~5 GB, it runs on the CPU) once, outside .venv, and runs the tests marked `timm`.
TIMM_VENV ?= .venv-timm
TIMM_PY := $(TIMM_VENV)/bin/python
TIMM_SPEC ?= torch==2.13.0 torchvision==0.28.0 timm

.PHONY: install demo test test-all test-timm test-browser test-wheel lint bench clean

install: $(STAMP)

$(STAMP): pyproject.toml setup.py Makefile
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade "pip>=23"
	$(if $(TORCH),$(PY) -m pip install -q "$(TORCH)" "$(EFFNET)",@echo "TORCH empty: not installing torch")
	$(PY) -m pip install -q -e ".[test,ray,lint,browser,onnx]"
	rm -f $(VENV)/.installed-*
	touch $@

demo: $(STAMP)
	$(VENV)/bin/slicecli run recipes/sample.toml --out demo_out

# ruff's rules: [tool.ruff] in pyproject.toml
lint: $(STAMP)
	$(VENV)/bin/ruff check slicecli tests benchmarks

test: $(STAMP)
	$(PY) -m pytest -q -m "not slow and not timm and not browser" $(PYTEST_ARGS)

# the HTML report in headless Chromium (Debian: apt-get install chromium chromium-driver; .ci/run
# installs them); skipped with the reason when they or selenium are missing, failed instead with
# SLICECLI_REQUIRE_BROWSER=1. The screenshot is kept in $(ARTIFACTS).
ARTIFACTS ?= $(CURDIR)/test-artifacts
test-browser: $(STAMP)
	SLICECLI_TEST_ARTIFACTS=$(ARTIFACTS) $(PY) -m pytest -q -m browser -rs tests/report/test_html_browser.py $(PYTEST_ARGS)
	@echo "browser test artifacts: $(ARTIFACTS)"

# the wheel as users install it: built from the checkout's files, installed with its learned extra
# into a fresh venv outside the checkout; slicecli models, run sample, localize --estimator bev-net
# (no weights path) and doctor from an empty folder (.ci/test-wheel; CI runs it)
test-wheel:
	PYTHON="$(PYTHON)" TORCH="$(TORCH)" EFFNET="$(EFFNET)" bash .ci/test-wheel

test-all: $(STAMP)
	$(PY) -m pytest -q -m "not timm" $(PYTEST_ARGS)

$(TIMM_VENV)/.installed: pyproject.toml
	test -x $(TIMM_PY) || $(PYTHON) -m venv $(TIMM_VENV)
	PIP_FIND_LINKS= $(TIMM_PY) -m pip install --isolated -q $(TIMM_SPEC) "$(EFFNET)"
	$(TIMM_PY) -m pip install -q -e ".[test]"
	touch $@

test-timm: $(TIMM_VENV)/.installed
	$(TIMM_PY) -m pytest -q -m timm $(PYTEST_ARGS)

bench: $(STAMP)
	$(PY) benchmarks/bench_osa.py

clean:
	rm -rf $(VENV) $(TIMM_VENV) demo_out .pytest_cache test-artifacts
