# Two entry points (README "Quick start"): `make demo` and `make test`.
# Each creates the virtual environment it needs on first use.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench fault-matrix subjects variation clean

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/sarcoscan demo

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy

# Unit and contract tests are CPU-bound and independent: one worker per core. Integration and
# system tests run real rigs and hosts, one rig at a time (two would compete for the cores); they
# keep about one core busy, so mypy (40 s from a cold cache) runs beside them at nice 19, and the
# target fails if either did. ruff (a fraction of a second) runs first.
test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/pytest -q -n auto tests/unit tests/contract
	@nice -n 19 $(VENV)/bin/mypy > $(VENV)/mypy.out 2>&1 & typing=$$!; \
	$(VENV)/bin/pytest -q tests/integration tests/system; tests=$$?; \
	wait $$typing; typed=$$?; echo "mypy:"; cat $(VENV)/mypy.out; \
	test $$tests -eq 0 && test $$typed -eq 0

# The full fault x phase cross product (docs/safety.md, "Fault matrix"): about 100 short scans, 20 min.
fault-matrix: $(STAMP)
	SARCOSCAN_FAULT_MATRIX_JSON=bench/results/fault_matrix.json \
		$(VENV)/bin/pytest -q -s -m "fault_matrix or not fault_matrix" tests/integration/shared_rig/test_fault_matrix.py

# Drawn subjects near the screening cut-off, each on its own rig (tests/integration/test_subject_scans.py): ~6 min.
subjects: $(STAMP)
	$(VENV)/bin/pytest -q -m subjects tests/integration/test_subject_scans.py

# A rig built with tolerances (--variation 1013): calibrate all, then the paper scan judged by the truth log
# (tests/integration/test_calibrated_scan.py): ~70 s.
variation: $(STAMP)
	$(VENV)/bin/pytest -q -m variation tests/integration/test_calibrated_scan.py

bench: $(STAMP)
	$(PY) -m bench

clean:
	rm -rf $(VENV) build *.egg-info
