# kinefuse developer loop. Each target works alone on a fresh machine with python3, gcc and make.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)
OUT    ?= out/demo
BENCH  ?= bench-results

.PHONY: all demo test bench bench-quick lint venv clean

all: test

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip >/dev/null 2>&1 || true
	$(PY) -m pip install --quiet -e '.[test,bench,lint]'
	@rm -f $(VENV)/.installed-*
	@touch $@

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/kinefuse demo --out $(OUT)

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	@mkdir -p $(BENCH)
	$(VENV)/bin/kinefuse bench all --json-dir $(BENCH)

bench-quick: $(STAMP)
	@mkdir -p $(BENCH)
	$(VENV)/bin/kinefuse bench all --quick --json-dir $(BENCH)

lint: $(STAMP)
	$(VENV)/bin/ruff check edge drivers firmware_proto tests
	$(VENV)/bin/mypy edge drivers firmware_proto

clean:
	rm -rf $(VENV) out $(BENCH) build *.egg-info
