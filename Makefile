# tvf — two-command quick start: `make demo`, `make test`.
PY ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench install clean

$(STAMP): pyproject.toml
	@test -x $(VPY) || $(PY) -m venv $(VENV)
	$(VPY) -m pip install --quiet --upgrade pip
	$(VPY) -m pip install --quiet -e '.[dev,ros2,bench]'
	@touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/tvf demo --out demo_out

test: $(STAMP)
	$(VPY) -m pytest tests

bench: $(STAMP)
	$(VPY) -m bench.run --out BENCHMARKS.md

clean:
	rm -rf $(VENV) demo_out .pytest_cache
