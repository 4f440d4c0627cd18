# knitsim: `make demo` and `make test` set everything up on first use.
PY      := .venv/bin/python
STAMP   := .venv/.installed
export TI_SKIP_VERSION_CHECK := ON
# taichi 1.7.4 ships wheels for CPython up to 3.12; tomllib needs 3.11
PYTHON  ?= $(shell for p in python3.12 python3.11 python3; do \
             command -v $$p >/dev/null 2>&1 && $$p -c 'import sys; sys.exit(not ((3, 11) <= sys.version_info[:2] <= (3, 12)))' 2>/dev/null && echo $$p && break; \
           done)

.PHONY: demo test setup system-deps bench clean

# the live window at a 33 ms simulation budget (the proportions and remeshing
# chosen to fit it, README "Frame budget"); `python main.py demo` runs the
# scene's own proportions on the loop lattice, about 3 frames/s on 2 cores
demo: setup
	$(PY) main.py demo --remesh --budget-ms 33

test: setup
	$(PY) -m pytest -q -n 2 --dist loadfile tests

bench: setup
	$(PY) main.py bench --suite core --out out/bench

setup: system-deps $(STAMP)

system-deps:
	@bash scripts/install-system-deps.sh

$(STAMP): requirements.txt
	@if [ -z "$(PYTHON)" ]; then echo "knitsim: error: needs Python 3.11 or 3.12 (python3.11 or python3.12 on PATH)" >&2; exit 1; fi
	@test -x .venv/bin/pip || { rm -rf .venv; $(PYTHON) -m venv .venv || { rm -rf .venv; echo "knitsim: error: '$(PYTHON) -m venv' failed (Debian/Ubuntu: apt-get install python3-venv)" >&2; exit 1; }; }
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt
	@touch $(STAMP)

clean:
	rm -rf out .pytest_cache
