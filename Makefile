# Everything starts from bare Python: `make test` and `make demo` create .venv themselves.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: test explore demo bench venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

# The real-autopilot tests (skipped without a SITL kit; each scenario in a private network
# namespace with a fresh SITL run folder, so the signing flight runs in a process of its own beside
# the others) and the protocol and deploy tests (single processes, about a third of a core: they
# mostly wait on real-time simulators and sockets) run beside the CPU-bound unit tests; then the
# multi-process swarm flights run alone (SITL, faults, and the network lab's, which fly two labs
# at once), so the whole suite stays near 15 minutes on 2 cores.
FLIGHTS := tests/sitl tests/faults tests/net
# Derandomized property tests (tests/conftest.py): the same examples every run, so CI cannot fail
# on one nobody has seen; `make explore` looks for new ones.
test: export HYPOTHESIS_PROFILE = ci
REAL_SIGNING := tests/real_autopilot/test_real_signing.py
test: $(STAMP)
	@rm -f .real_autopilot.log .real_signing.log .light.log; \
	$(PY) -m pytest -q -p no:cacheprovider tests/real_autopilot --ignore=$(REAL_SIGNING) > .real_autopilot.log 2>&1 & real=$$!; \
	$(PY) -m pytest -q -p no:cacheprovider $(REAL_SIGNING) > .real_signing.log 2>&1 & signing=$$!; \
	$(PY) -m pytest -q -p no:cacheprovider tests --ignore=tests/unit --ignore=tests/runtime \
	    --ignore=tests/real_autopilot $(FLIGHTS:%=--ignore=%) > .light.log 2>&1 & light=$$!; \
	$(PY) -m pytest -q --durations=15 tests/unit tests/runtime; unit=$$?; \
	wait $$light; lightrc=$$?; echo "--- tests/protocol tests/deploy:"; cat .light.log; \
	wait $$signing; signingrc=$$?; echo "--- $(REAL_SIGNING):"; cat .real_signing.log; \
	wait $$real; realrc=$$?; echo "--- tests/real_autopilot:"; cat .real_autopilot.log; \
	$(PY) -m pytest -q --durations=15 -p no:cacheprovider $(FLIGHTS); rest=$$?; \
	test $$unit -eq 0 -a $$lightrc -eq 0 -a $$signingrc -eq 0 -a $$realrc -eq 0 -a $$rest -eq 0

explore: $(STAMP)
	HYPOTHESIS_PROFILE=explore $(PY) -m pytest -q -p no:cacheprovider tests/unit -k 'not bench'

demo: $(STAMP)
	$(VENV)/bin/swarm-sim --drones 5

bench: $(STAMP)
	$(PY) bench/control.py
	$(PY) bench/sitl.py
	$(PY) bench/loop.py

clean:
	rm -rf $(VENV) runs .pytest_cache
