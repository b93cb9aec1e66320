# mcjax: every target that needs the virtualenv depends on it, so a fresh clone needs only
# `make run` or `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv test test-all run bench lint clean reproduction studies rare-events rare-estimates \
  mutate splitting splitting-runs

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

# two test workers (an idle one takes queued tests from the other, so one slow test at the end
# does not leave a core idle); test-all keeps each file on one worker (its module-scoped
# studies run once)
test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist worksteal

test-all: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile -m ''

run: $(STAMP)
	$(BIN)/mcjax run sweeps/demo.toml --out results/demo --overwrite

# docs/reproduction.md: Table III (300 episodes x 3 planners) in each variant, then the page
REPRO := results/reproduction
reproduction: $(STAMP)
	for v in code reference paper; do \
	  $(BIN)/mcjax run sweeps/table3.toml --out $(REPRO)/$$v --set variant=$$v --overwrite --quiet \
	    > /dev/null || exit 1; done
	$(BIN)/python analysis/reproduction.py --code $(REPRO)/code --reference $(REPRO)/reference \
	  --paper $(REPRO)/paper --out docs/reproduction.md

# docs/studies.md: proposed vs IA-BMPC in Section V-B and the default scenario (100 episodes
# each), the dense 5-SV study (200 episodes), with episode figures in docs/figures/
STUDIES := results/studies
studies: $(STAMP)
	for s in section5b ia_bmpc dense; do \
	  $(BIN)/mcjax run sweeps/$$s.toml --out $(STUDIES)/$$s --traces --overwrite --quiet \
	    > /dev/null || exit 1; done
	$(BIN)/python analysis/studies.py --section5b $(STUDIES)/section5b \
	  --default $(STUDIES)/ia_bmpc --dense $(STUDIES)/dense --out docs/studies.md

# docs/rare_events.md: known answers and brute force (in the script), then DMPC's collisions
# by plain MC (10,000 episodes) against mcjax estimate (<= 1,000), and DMPC's near misses at
# two margins
RARE := results/rare
rare-events: $(STAMP)
	$(BIN)/mcjax run sweeps/dmpc_collisions.toml --out $(RARE)/dmpc_plain --overwrite --quiet \
	  > /dev/null
	$(MAKE) rare-estimates
	$(BIN)/python analysis/rare_events.py --plain $(RARE)/dmpc_plain \
	  --collision $(RARE)/dmpc_subset $(RARE)/dmpc_design \
	  --rare $(RARE)/near_miss_subset $(RARE)/near_miss_subset_is $(RARE)/near_miss_025 \
	  --out docs/rare_events.md

# the estimates of docs/rare_events.md (their wall times are on the page)
rare-estimates: $(STAMP)
	$(BIN)/mcjax estimate sweeps/dmpc_collisions.toml --out $(RARE)/dmpc_subset --overwrite \
	  --quiet > /dev/null
	$(BIN)/mcjax estimate sweeps/dmpc_collisions.toml --out $(RARE)/dmpc_design --overwrite \
	  --method design --per-level 150 --batch 200 --quiet > /dev/null
	$(BIN)/mcjax estimate sweeps/rare_near_miss.toml --out $(RARE)/near_miss_subset \
	  --overwrite --quiet > /dev/null
	$(BIN)/mcjax estimate sweeps/rare_near_miss.toml --out $(RARE)/near_miss_subset_is \
	  --overwrite --method subset-is --per-level 500 --batch 500 --quiet > /dev/null
	$(BIN)/mcjax estimate sweeps/rare_near_miss.toml --out $(RARE)/near_miss_025 \
	  --overwrite --event 'min_d_sv0 < 0.25' --quiet > /dev/null

# docs/splitting_ladder.md (the known-answer ladder of splitting along time) and
# docs/splitting_runs.md (DMPC in the loop: its near misses by splitting with the running gap,
# time-scaled, and with the anticipated gap as the score; then DMPC and the proposed planner
# side by side on collisions and near misses by --method auto, on common random numbers)
SPLIT := results/splitting
splitting: $(STAMP)
	$(BIN)/python analysis/splitting_ladder.py --repeats 200 --out docs/splitting_ladder.md \
	  > /dev/null
	$(MAKE) splitting-runs

splitting-runs: $(STAMP)
	$(BIN)/mcjax estimate sweeps/rare_near_miss.toml --out $(SPLIT)/near_miss_gap \
	  --method splitting --population 100 --replicates 4 --budget 8000 --time-scaled \
	  --overwrite --quiet > /dev/null
	$(BIN)/mcjax estimate sweeps/rare_near_miss.toml --out $(SPLIT)/near_miss_dpred \
	  --method splitting --population 100 --replicates 4 --budget 8000 \
	  --score min_dpred_sv0 --threshold 0.3 --direction below --overwrite --quiet > /dev/null
	$(BIN)/mcjax estimate sweeps/rare_near_miss.toml --out $(SPLIT)/near_miss_dpred025 \
	  --method splitting --population 100 --replicates 4 --budget 4000 \
	  --score min_dpred_sv0 --threshold 0.3 --direction below \
	  --set metrics.anticipation_s=0.25 --overwrite --quiet > /dev/null
	for s in collisions near_miss; do \
	  $(BIN)/mcjax estimate sweeps/planners_$$s.toml --out $(SPLIT)/planners_$$s \
	    --overwrite --quiet > /dev/null || exit 1; done
	$(BIN)/python analysis/splitting_runs.py $(SPLIT)/near_miss_gap $(SPLIT)/near_miss_dpred \
	  $(SPLIT)/near_miss_dpred025 --planners $(SPLIT)/planners_collisions \
	  $(SPLIT)/planners_near_miss --out docs/splitting_runs.md > /dev/null

# docs/figures/episode.gif (README): IA-BMPC's episode 0 of sweeps/ia_bmpc.toml, run as a study
# and then replayed from the run's recorded inputs (the replay checks the row's metrics)
ANIM := results/animation
.PHONY: animation
animation: $(STAMP)
	$(BIN)/mcjax run sweeps/ia_bmpc.toml --episodes 1 --out $(ANIM) --executor serial \
	  --overwrite --quiet > /dev/null
	rm -f docs/figures/episode.gif
	$(BIN)/mcjax episode --from $(ANIM) --planner ia-bmpc --episode 0 --dpi 80 \
	  --animate docs/figures/episode.gif > /dev/null

# the extra mcjax[commonroad] in an environment of its own: commonroad-clcs (pulled in by
# commonroad-crime) pins osqp ~= 0.6.5, where qpsolvers no longer offers OSQP, so mcjax's
# decision.qp_solver = "osqp" would be refused in mcjax's own environment (README)
CR_VENV := .venv-cr
CR_STAMP := $(CR_VENV)/.installed
.PHONY: venv-commonroad test-commonroad
venv-commonroad: $(CR_STAMP)

$(CR_STAMP): pyproject.toml
	test -x $(CR_VENV)/bin/python || $(PY) -m venv $(CR_VENV)
	$(CR_VENV)/bin/python -m pip install -q --upgrade pip
	$(CR_VENV)/bin/python -m pip install -q -e '.[test,commonroad]'
	touch $(CR_STAMP)

test-commonroad: $(CR_STAMP)
	$(CR_VENV)/bin/python -m pytest -q tests/test_commonroad.py -W ignore::DeprecationWarning

bench: $(STAMP)
	$(BIN)/mcjax bench traffic
	$(BIN)/mcjax bench step

# mutation testing of the core modules (mutmut; a seeded sample per module, SAMPLE=0: all)
SAMPLE ?= 60
mutate: $(STAMP)
	$(BIN)/python -m pip install -q "mutmut>=3.3,<4"
	$(BIN)/python .ci/mutate.py --sample $(SAMPLE)

lint: $(STAMP)
	$(BIN)/ruff check mcjax tests analysis

clean:
	rm -rf $(VENV) results .pytest_cache mutants
