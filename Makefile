# Longest-pitch pipeline: Modelica -> CasADi -> FMUs and plan -> co-simulation -> report.
# `make cosim` and `make test` set everything up on a fresh machine.
PY      := .venv/bin/python
STAMP   := .venv/.installed
MODEL   ?= LWRPitch.LWR4PlusPitch
# the folder holding MODEL's Modelica package (a package of your own: MODELICA_DIR=path/to/its/parent)
MODELICA_DIR ?= modelica
MODEL_ID := $(lastword $(subst ., ,$(MODEL)))
FMU_ME  := fmus/$(MODEL_ID)_me.fmu
FMU_CS  := fmus/$(MODEL_ID)_cs.fmu
PLAN_CONFIG  ?= planner/configs/lwr4plus.toml
PLAN_DIR     ?= out/plan
COSIM_CONFIG ?= cosim/configs/default.toml
RUN_DIR      ?= runs/nominal
SWEEP_DIR    ?= runs/sweep
SCENARIO     ?=
QUIET        ?=
QUIET_FLAG   := $(if $(filter-out 0 no false,$(QUIET)),--quiet)

MODELICA_SRC := $(shell find $(sort $(MODELICA_DIR) modelica) -name '*.mo' -o -name package.order)
MODEL_SRC    := $(wildcard model/*.py)
EXPORT_SRC   := $(shell find export -type f \( -name '*.py' -o -name '*.c' -o -name '*.h' \) 2>/dev/null)
PLANNER_SRC  := $(shell find planner -type f \( -name '*.py' -o -name '*.toml' \) 2>/dev/null)
SHARED_SRC   := $(wildcard atomicdir/*.py tomlconfig/*.py)
COSIM_SRC    := $(shell find cosim -type f \( -name '*.py' -o -name '*.toml' -o -name '*.dbc' \) 2>/dev/null)

.PHONY: setup fmu plan cosim sweep test bench clean

# What the FMUs and the plan were made from: the model, its folder (and the plan's config). File times alone miss
# a switch of MODELICA_DIR back to an older source, or to a model of the same last name (fmus/ holds one FMU pair
# per last name). Each stamp is rewritten, when make reads this file, only if its text changed: the FMUs and the
# plan depend on it, so they are rebuilt then (and `make -n` / `make -q` still tell an up-to-date build; one with
# other variables rewrites it too, which costs one rebuild more later, never a stale one).
FMU_SOURCE  := .make/fmu-$(MODEL_ID).source
PLAN_SOURCE := .make/plan-$(firstword $(shell echo '$(abspath $(PLAN_DIR))' | cksum)).source
FMU_MADE_FROM  := $(MODEL) $(abspath $(MODELICA_DIR))
PLAN_MADE_FROM := $(MODEL) $(abspath $(MODELICA_DIR)) $(abspath $(PLAN_CONFIG)) -> $(abspath $(PLAN_DIR))
stamp = mkdir -p .make; echo '$(2)' | cmp -s - $(1) || echo '$(2)' > $(1)
_ := $(shell $(call stamp,$(FMU_SOURCE),$(FMU_MADE_FROM)); $(call stamp,$(PLAN_SOURCE),$(PLAN_MADE_FROM)))

setup: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e .
	@touch $@

fmu: $(FMU_ME) $(FMU_CS)

$(FMU_ME) $(FMU_CS) &: $(STAMP) $(MODELICA_SRC) $(MODEL_SRC) $(EXPORT_SRC) $(FMU_SOURCE)
	$(PY) -m export --model $(MODEL) --modelica-dir $(MODELICA_DIR) --out fmus

plan: $(PLAN_DIR)/plan.json

$(PLAN_DIR)/plan.json: $(STAMP) $(MODELICA_SRC) $(MODEL_SRC) $(PLANNER_SRC) $(SHARED_SRC) $(PLAN_CONFIG) $(PLAN_SOURCE)
	$(PY) -m planner --config $(PLAN_CONFIG) --modelica-dir $(MODELICA_DIR) --model $(MODEL) --out $(PLAN_DIR) $(QUIET_FLAG)

cosim: fmu plan
	$(PY) -m cosim --config $(COSIM_CONFIG) --modelica-dir $(MODELICA_DIR) --model $(MODEL) --plan $(PLAN_DIR) --fmu $(FMU_CS) --out $(RUN_DIR) $(if $(SCENARIO),--scenario $(SCENARIO)) $(QUIET_FLAG)

# the plan under one model error at a time ([sweep] of COSIM_CONFIG; SCENARIO names its base): cosim/sweep.py
sweep: fmu plan
	$(PY) -m cosim --sweep --config $(COSIM_CONFIG) --modelica-dir $(MODELICA_DIR) --model $(MODEL) --plan $(PLAN_DIR) --fmu $(FMU_CS) --out $(SWEEP_DIR) $(if $(SCENARIO),--scenario $(SCENARIO)) $(QUIET_FLAG)

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP) fmu plan
	$(PY) -m benchmarks

clean:
	rm -rf fmus/*.fmu fmus/.build* out runs logs build .pytest_cache .make
