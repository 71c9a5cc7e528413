# The two commands of the README:
#   make run    the main job: `ppl-ood reproduce textures --preset quick` (<= 15 min), prints the table
#   make test   install what the tests need, lint, and run the test suite (what CI runs)
#   make tutorial   every chapter of tutorials/ at the tutorial's scale, claims checked (<= 10 min)
#   make notebooks  the chapters as executed notebooks in runs/tutorial/notebooks, published as
#                   HTML (and the exercises' student version) in docs/tutorial/pages ([tutorial] extra)
#
# torch is installed first and pinned: on this project's machines `torch==2.13.0` is a CPU
# build that pip takes from local disk; any other spec downloads a multi-GB CUDA build.
# Elsewhere, override it: `make test TORCH_SPEC='torch>=2.2,<3'`.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
RUN_DIR ?= runs/textures-quick
DATA_DIR ?= runs/quick
# Test processes (pytest-xdist): both cores of the project's machine; each module stays on one.
TEST_WORKERS ?= 2
BIN := $(VENV)/bin

.PHONY: install run data test tutorial notebooks clean

$(BIN)/.installed: pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet "$(TORCH_SPEC)"
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $@

install: $(BIN)/.installed

run: install
	$(BIN)/ppl-ood reproduce textures --preset quick --seeds 1 --workers 2 --out $(RUN_DIR)

data: install
	$(BIN)/ppl-ood generate --scenario all --env all --motions 200 --seed 0 --workers 2 --resume --out $(DATA_DIR)/data
	$(BIN)/ppl-ood show $(DATA_DIR)/data --out $(DATA_DIR)/figures

test: install
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadgroup

tutorial: install
	$(BIN)/python -m ppl_ood.tutorial --scale full

notebooks: install
	$(BIN)/python -m pip install --quiet -e ".[tutorial]"
	$(BIN)/python -m ppl_ood.tutorial --notebooks runs/tutorial/notebooks --publish docs/tutorial/pages

clean:
	rm -rf $(VENV) runs .pytest_cache
