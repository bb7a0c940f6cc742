# The two commands of the README: `make demo` (the main job) and `make test` (the tests).
# Both set up what they need on first use: a Python venv with torch==2.13.0 (libtorch for
# tch) and the ImageNet weights, kept under ~/.cache/terrasense and linked here as .venv.
SHELL := /bin/bash
export VIRTUAL_ENV := $(CURDIR)/.venv
export PATH := $(CURDIR)/.venv/bin:$(PATH)
export LIBTORCH_USE_PYTORCH := 1
export TERRASENSE_WEIGHTS ?= $(CURDIR)/.venv/share/terrasense/efficientnet-lite0.safetensors
# Deterministic, and avoids the OpenMP spin-waits measured on 2 cores (shared/NOTES.md).
export OMP_NUM_THREADS ?= 1

CARGO ?= cargo

.PHONY: setup chromium postgresql build release test lint demo bench screenshots clean-venv

setup: .venv/.terrasense-ready chromium postgresql

# Debian's chromium, for the dashboard's browser test; checked at every setup, installed once.
chromium:
	@bash scripts/install-chromium.sh

# Debian's postgresql, for the store's tests on the PostgreSQL backend; installed once.
postgresql:
	@bash scripts/install-postgresql.sh

.venv/.terrasense-ready: scripts/requirements.txt scripts/requirements-test.txt scripts/convert_weights.py scripts/setup-venv.sh
	bash scripts/setup-venv.sh

build: setup
	$(CARGO) build

release: setup
	$(CARGO) build --release

lint: setup
	$(CARGO) fmt --check
	$(CARGO) clippy --all-targets -- -D warnings

# The core API suites once more with the metadata on PostgreSQL (a throwaway cluster per
# server, tests/pg_support); the queue's suite runs on both backends within `cargo test`.
PG_SUITES := --test api_service --test api_uploads --test api_ingest --test api_maps \
	--test queue_api --test api_pipeline

test: setup lint
	$(CARGO) test
	TERRASENSE_TEST_BACKEND=postgres $(CARGO) test $(PG_SUITES)
	bash scripts/schemathesis.sh target/debug/terrasense

demo: release
	bash scripts/demo.sh

# Refreshes docs/img/dashboard-*.png from the browser test's run.
screenshots: setup
	TERRASENSE_SCREENSHOTS=$(CURDIR)/docs/img $(CARGO) test --test dashboard_browser

# BENCH="stft preprocess" selects some; see scripts/bench.sh.
bench: release
	bash scripts/bench.sh
