# Two set-up commands for a fresh machine: `make run` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test install bench clean lock mutants mutants-resume

$(BIN)/python:
	$(PY) -m venv $(VENV)

# Exact versions from requirements.lock, then the package itself without touching them.
$(STAMP): pyproject.toml requirements.lock | $(BIN)/python
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -r requirements.lock
	$(BIN)/pip install --quiet --no-deps -e .
	$(BIN)/rerun analytics disable > /dev/null 2>&1 || true  # no usage data from the Rerun CLI
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(BIN)/darc up --scenario A --method PO-HU --steps 500

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/darc bench planner --json

# Regenerate requirements.lock from pyproject.toml's bounded ranges (pip-tools, in a scratch venv).
lock:
	rm -rf .lockvenv && $(PY) -m venv .lockvenv && .lockvenv/bin/pip install --quiet pip-tools
	.lockvenv/bin/pip-compile --quiet --extra test --strip-extras --no-emit-index-url --no-emit-find-links \
		-o requirements.lock pyproject.toml
	rm -rf .lockvenv

# Mutation testing (README, Mutation testing): mutmut 3 in its own venv, which sees the project's
# venv through a .pth file (nothing is added to requirements.lock). It runs in a copy of the
# sources under mutants/ (gitignored), never in the working tree. Not part of `make test`.
MUTVENV := .venv-mutants
MUTDIR := mutants
MUTMUT_VERSION := 3.8.1
# The mutants run (fnmatch patterns on mutmut's names; `?` stands for its class separator): the
# numeric core, the model's kinematics, Jacobian and integrate, the proto validators and the
# eq. (20) accounting. `make mutants MUTANTS='services.planner.riccati.*'` narrows it.
ROBOT_FNS := integrate clip_theta within_limits fk fk_jacobian jacobian
RICCATI_FNS := check_horizon increments input_matrix solve_reference control_law evaluate_numpy
MUTANTS ?= $(foreach f,$(RICCATI_FNS),'services.planner.riccati.x_$(f)__mutmut_*') 'services.planner.fast.*' \
	'services.domain.cost.*' $(foreach f,apply total_cost tracking_error,'services.simulator.episode.x?Simulation?$(f)__mutmut_*') \
	$(foreach f,wrap_angle rpy_from_matrix euler_rate_inverse,'services.domain.robot.x_$(f)__mutmut_*') \
	$(foreach f,$(ROBOT_FNS),'services.domain.robot.x?FetchModel?$(f)__mutmut_*') \
	$(foreach f,validate _array _int _float,'proto.schema.x_$(f)__mutmut_*')

$(MUTVENV)/.installed: $(STAMP)
	$(PY) -m venv $(MUTVENV)
	$(MUTVENV)/bin/pip install --quiet "mutmut==$(MUTMUT_VERSION)"
	echo "import site; site.addsitedir('$$($(BIN)/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")')" \
		> "$$($(MUTVENV)/bin/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")/darc_main_venv.pth"
	touch $@

# mutmut re-runs every mutant named on its command line, checked or not, so `make mutants` starts
# over from a fresh mutants/mutants tree (mutmut 3.8.1 keeps an old mutated file while it measures
# coverage, so a changed source got its mutants from stale line numbers). `make mutants-resume`
# runs only the not-checked ones against the sources as they were, with the current tests; the
# test-to-function map is emptied so that mutmut maps every test afresh (it maps only tests it
# has not seen: an edited test kept a stale map and its mutants were reported as survivors).
# Equivalent mutants are listed with the reason in tests/mutants_equivalent.txt.
MUTJOBS ?= 2
MUTRUN = cd $(MUTDIR) && nice -n 19 ../$(MUTVENV)/bin/mutmut run --max-children $(MUTJOBS)
define mutants_score
	cd $(MUTDIR) && ../$(MUTVENV)/bin/mutmut results --all true > results.txt
	$(BIN)/python tests/mutation_score.py --equivalent tests/mutants_equivalent.txt --mutants-dir $(MUTDIR)/mutants \
		$(MUTANTS) < $(MUTDIR)/results.txt | tee $(MUTDIR)/score.txt
endef

mutants: $(MUTVENV)/.installed
	rm -rf $(MUTDIR)/mutants
	mkdir -p $(MUTDIR)
	tar cf - services proto darc models tests pyproject.toml | tar xf - -C $(MUTDIR)
	$(MUTRUN) $(MUTANTS)
	$(mutants_score)

mutants-resume: $(MUTVENV)/.installed
	tar cf - tests | tar xf - -C $(MUTDIR)
	$(BIN)/python -c "import json, sys; p = sys.argv[1]; d = json.load(open(p)); \
		d.update(tests_by_mangled_function_name={}, duration_by_test={}); json.dump(d, open(p, 'w'))" \
		$(MUTDIR)/mutants/mutmut-stats.json
	cd $(MUTDIR) && ../$(MUTVENV)/bin/mutmut results --all true > results.txt
	$(BIN)/python tests/mutation_score.py --unchecked $(MUTANTS) < $(MUTDIR)/results.txt > $(MUTDIR)/unchecked.txt
	if grep -q . $(MUTDIR)/unchecked.txt; then $(MUTRUN) $$(cat unchecked.txt); fi
	$(mutants_score)

clean:
	rm -rf $(VENV) $(MUTVENV) $(MUTDIR)
