# The two commands of the README:  make demo  (the emulated rig, end to end)  and  make test.
# Each creates .venv and installs what it needs on first use.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.egoguide-installed

.PHONY: demo test lint typecheck pytest bench paper-tables fuzz clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	@# torch first, pinned: a bare torch requirement would pull a multi-GB CUDA build.
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q torch==2.13.0
	@# systemd-python needs libsystemd-dev + pkg-config; without them the notify-socket fallback is used.
	$(PY) -m pip install -q -e '.[all]' || { \
	  echo "note: installing without the systemd extra (needs libsystemd-dev, pkg-config)"; \
	  $(PY) -m pip install -q -e '.[edge,workstation,dev]'; }
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/egoguide demo

lint: $(STAMP)
	$(VENV)/bin/ruff check protocol common hw calibration sim edge workstation cli tests benchmarks

typecheck: $(STAMP)
	VENV=$(VENV) scripts/typecheck protocol common hw calibration sim edge workstation cli

pytest: $(STAMP)
	@# pytest's exit code 5 means no test was collected: a broken suite, never a pass.
	scripts/netns $(PY) -m pytest -q $(PYTEST_ARGS); rc=$$?; \
	  if [ $$rc = 5 ]; then echo "pytest collected no tests" >&2; exit 1; fi; exit $$rc

test: lint typecheck pytest

# Every figure but the paper tables (about an hour on 2 cores: `make paper-tables`).
bench: $(STAMP)
	for b in benchmarks/*.py; do case $$b in *paper_tables*) continue;; esac; \
	  scripts/netns $(PY) $$b || exit 1; done

paper-tables: $(STAMP)
	scripts/netns $(PY) benchmarks/paper_tables.py --profile quick

fuzz: $(STAMP)
	$(VENV)/bin/egoguide fuzz --seconds 60

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache

# The diagnosis ladder's memorise rung (workstation/policy/README.md): pretrain the frozen encoder once
# (kept in $(LADDER)/encoder), collect 2 demonstrations on the first 2 trial layouts, train Wrist-Only on
# their cached features, evaluate on those layouts. LADDER=DIR to keep the outputs elsewhere.
LADDER ?= /tmp/egoguide-ladder
.PHONY: ladder-memorise
ladder-memorise: $(STAMP)
	test -f $(LADDER)/encoder/config.json || $(VENV)/bin/egoguide sim pretrain-encoder --out $(LADDER)/encoder --images 6000 --steps 700 --threads 1
	rm -rf $(LADDER)/mem $(LADDER)/mem-base
	$(VENV)/bin/egoguide sim collect --task pick_cube --mode unguided --layouts trials --episodes 2 --seed 0 --out $(LADDER)/mem
	$(VENV)/bin/egoguide train base --data $(LADDER)/mem --config workstation/policy/ladder/memorise.toml --encoder-path $(LADDER)/encoder --steps 5000 --ema-decay 0.99 --out $(LADDER)/mem-base --threads 1 --no-progress
	$(VENV)/bin/egoguide eval --ckpt $(LADDER)/mem-base --task pick_cube --trials 2 --seed 0 --threads 1
