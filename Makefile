# make setup | demo | test | bench | report   (each runs setup first; setup is idempotent and quick)
SHELL := /bin/bash
ROOT := $(abspath $(dir $(lastword $(MAKEFILE_LIST))))
ENV := source $(ROOT)/tools/env.sh &&
PYTEST_ARGS ?=

.PHONY: setup demo test test-fast bench soak report report-quick lint clean

setup:
	@$(ROOT)/tools/setup.sh

demo: setup
	@$(ENV) bash $(ROOT)/tools/demo.sh

test:
	@DLGPD_TEST_PKGS=1 $(ROOT)/tools/setup.sh
	@$(ENV) cd $(ROOT) && python -m pytest $(PYTEST_ARGS)

test-fast: setup
	@$(ENV) cd $(ROOT) && python -m pytest -m "not slow" $(PYTEST_ARGS)

bench: setup
	@$(ENV) cd $(ROOT) && python bench/run.py

soak: setup
	@$(ENV) cd $(ROOT) && python bench/soak.py $(SOAK_ARGS)

report: setup
	@$(ENV) cd $(ROOT) && ./dlgpd report $(REPORT_ARGS)

report-quick: setup
	@$(ENV) cd $(ROOT) && ./dlgpd report --quick --out reports/quick $(REPORT_ARGS)

lint: setup
	@$(ENV) cd $(ROOT) && ruff check . && ruff format --check .

clean:
	rm -rf $(ROOT)/ros_ws/build $(ROOT)/ros_ws/install $(ROOT)/ros_ws/log $(ROOT)/ros_ws/.build-stamp
