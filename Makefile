# Build scaffolding for gaps-toolkit.  GNU make; recipes are indented with tabs.
#
# Every pip call runs with PIP_CONSTRAINT pointing at our constraints.txt.  That
# *replaces* (not adds to) a `constraint = ...` set in a machine-wide pip config
# such as /etc/xdg/pip/pip.conf, while keeping the rest of that config (CA
# certificate, local indexes), which a proxied machine may need to reach PyPI.
# The editable install uses --no-build-isolation against the setuptools/wheel
# pinned in constraints.txt and already in the venv, so the build backend is
# pinned too.  (With pip 26.3, PIP_CONSTRAINT does NOT reach pip's isolated
# build env -- only --build-constraint/PIP_BUILD_CONSTRAINT does, and pip
# refuses that together with --no-build-isolation, so it is not set here.)
# A build requirement added to [build-system] must therefore also be added to
# the `install --upgrade` line below and pinned in constraints.txt.

PY ?= python3
VENV = .venv
VPY = $(VENV)/bin/python
STAMP = $(VENV)/.installed

PIP_ENV = PIP_CONSTRAINT=$(CURDIR)/constraints.txt PIP_DISABLE_PIP_VERSION_CHECK=1
PIP = $(PIP_ENV) $(VPY) -m pip

.DEFAULT_GOAL := help

.PHONY: help venv run test test-slow bench bench-all sample clean web-tools

help:
	@echo "Targets:"
	@echo "  make venv       create $(VENV) and install the project (editable) with the test and analysis extras, pinned by constraints.txt"
	@echo "  make run        train on lqr1d with GAPS: $(VENV)/bin/gaps train --env lqr1d --algo gaps"
	@echo "  make test       fast tests: pytest -m \"not slow\""
	@echo "  make test-slow  only the slow tests: pytest -m slow"
	@echo "  make bench      the cost of a run (issue 13's table, a few minutes): benchmarks/bench_cost.py"
	@echo "  make bench-all  run every benchmarks/bench_*.py"
	@echo "  make sample     regenerate the committed sample recording (recordings/$(SAMPLE).mcap)"
	@echo "  make clean      remove $(VENV), build artefacts and caches (recordings/ is kept)"
	@echo "  make web-tools  headless Chromium (Debian) + puppeteer-core (npm, into .web/) for benchmarks/bench_web_view.py"

venv: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	test -x $(VPY) || $(PY) -m venv $(VENV)
	$(PIP) install --upgrade pip setuptools wheel
	$(PIP) install --no-build-isolation -c constraints.txt -e '.[test,analysis]'
	touch $@

SAMPLE = sample-lqr1d-gaps

# The committed sample: a short lqr1d GAPS run with two expansions (tests read it).
sample: $(STAMP)
	$(VENV)/bin/gaps train --env lqr1d --algo gaps --iterations 30 --seed 0 --quiet --force --no-rerun --out recordings/$(SAMPLE)

run: $(STAMP)
	$(VENV)/bin/gaps train --env lqr1d --algo gaps

test: $(STAMP)
	$(VPY) -m pytest -m "not slow"

# pytest exits 5 when nothing is selected; having no slow tests is not a failure.
test-slow: $(STAMP)
	$(VPY) -m pytest -m slow || { rc=$$?; [ $$rc -eq 5 ] && echo "no slow tests selected"; [ $$rc -eq 5 ]; }

bench: $(STAMP)
	$(VPY) benchmarks/bench_cost.py

bench-all: $(STAMP)
	@set -e; found=0; \
	for f in benchmarks/bench_*.py; do \
		[ -e "$$f" ] || continue; \
		found=1; \
		echo "== $$f"; \
		$(VPY) "$$f"; \
	done; \
	[ $$found -eq 1 ] || echo "no benchmarks/bench_*.py yet"

clean:
	rm -rf $(VENV) build dist *.egg-info .pytest_cache
	find . -path ./recordings -prune -o -name __pycache__ -type d -prune -exec rm -rf {} +

# Only for looking at the web viewer (benchmarks/bench_web_view.py, tests/test_rerun_web.py);
# `make test` never needs it. apt-get needs root (it is on this project's machines).
web-tools:
	command -v chromium >/dev/null || { apt-get update && apt-get install -y chromium; }
	test -d .web/node_modules/puppeteer-core || npm install --prefix .web --no-save --no-package-lock puppeteer-core@24
