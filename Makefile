# Two commands a newcomer needs:  `make evaluate` (the main job) and `make test`.
# Each creates or updates the local virtual environment .venv on first use.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed

.PHONY: evaluate reproduce demo test test-fast lint bench clean-venv

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

# Closed-loop evaluation of GEFU@2 DBL; on a fresh clone it first records sim data, builds the
# cache and trains the quick-profile checkpoint (all cached under data/ and checkpoints/).
evaluate: $(STAMP)
	$(BIN)/gefu-sim evaluate --policy dbl

# The quick study (studies/quick.toml; ~136 min on 2 cores with AMX-bf16, see README Results; resumable); writes results/README.md.
reproduce: $(STAMP)
	$(BIN)/gefu-sim reproduce --study quick

demo: $(STAMP)
	$(BIN)/gefu-sim demo

# Everything: the linter, then every test (the slow end-to-end ones included). CI runs this.
test: lint
	$(BIN)/python -m pytest

# For development: the tests not marked slow (a few minutes less).
test-fast: $(STAMP)
	$(BIN)/python -m pytest -m "not slow"

lint: $(STAMP)
	$(BIN)/ruff check gefu_sim tests

bench: $(STAMP)
	$(BIN)/gefu-sim bench all

clean-venv:
	rm -rf $(VENV)
