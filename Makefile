# Set-up is part of every target: a fresh machine needs only Python 3.11 and root.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# Debian libraries the open3d wheel loads at import time.
DEBS   := libusb-1.0-0 libgl1 libegl1 libgomp1
# Debian packages only the tests need: headless Chromium for the slf-view browser test
# (WebGL2 through its bundled SwiftShader, no GPU); Node.js to run the page's reader of
# photograph.slf against the Python one.
TEST_DEBS := chromium nodejs
SUDO   := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: demo test test-heavy bench lint setup system-deps test-deps clean

setup: system-deps $(STAMP)

# Install the Debian packages of $(1) that are missing (apt only when one is).
define apt_install_missing
	@missing=""; for p in $(1); do \
	  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "install ok installed" || missing="$$missing $$p"; \
	done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  $(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq $$missing; \
	fi
endef

system-deps:
	$(call apt_install_missing,$(DEBS))

test-deps:
	$(call apt_install_missing,$(TEST_DEBS))

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)

# Reinstall only when pyproject.toml changes.
$(STAMP): pyproject.toml | $(VENV)/bin/python
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

# One BLAS thread per process: with OpenBLAS's default two threads the many small dense
# solves of the estimate stage ran 10 to 30 times slower on this 2-core machine whenever
# anything else was running (measured: FQ training 88 s against 11 s).
export OPENBLAS_NUM_THREADS ?= 1

# Two test processes (pytest-xdist, whole files to a process so module fixtures are built
# once), then the wall-clock tests alone, so that the other process's load cannot skew them.
# The 15 slowest tests are listed, to see where the minutes go. Tests marked heavy (a
# minute or more each, covered in part by faster ones) run in make test-heavy, which CI
# runs after make test: make test stays within 10 minutes on 2 cores.
TEST_WORKERS ?= 2
test: setup test-deps lint
	$(PY) -m pytest -q tests --ignore=tests/bench -m "not timing and not heavy" \
		-n $(TEST_WORKERS) --dist loadfile --durations=15
	$(PY) -m pytest -q tests --ignore=tests/bench -m "timing and not heavy"

test-heavy: setup test-deps
	$(PY) -m pytest -q tests --ignore=tests/bench -m heavy -n $(TEST_WORKERS) --dist loadfile \
		--durations=10

bench: setup
	$(PY) -m tests.bench

demo: setup
	$(VENV)/bin/slf-capture demo-session --rig rigs/sim.toml
	$(VENV)/bin/slf-reconstruct demo-session register
	$(VENV)/bin/slf-reconstruct demo-session merge
	$(VENV)/bin/slf-reconstruct demo-session basemesh
	$(VENV)/bin/slf-reconstruct demo-session cameras
	$(VENV)/bin/slf-estimate demo-session
	$(VENV)/bin/slf-render demo-session --heldout --orbit 72 --lod --video demo-session/render/orbit.mp4
	$(VENV)/bin/slf-render demo-session report
	@echo "demo: the session report demo-session/report.html (open it in a browser); photos in demo-session/capture/images/, contact sheet demo-session/capture/contact-sheet.png, meshes in demo-session/reconstruct/, the 3D photograph demo-session/estimate/*/photograph.slf (view it: .venv/bin/slf-view demo-session) and its report.json, renders and photo|render|difference sheets in demo-session/render/*/, video demo-session/render/orbit.mp4, manifest demo-session/session.json"

clean:
	rm -rf $(VENV) demo-session bench-results .pytest_cache
