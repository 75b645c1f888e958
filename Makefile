# One-command set-up: every target creates or reuses .venv and installs what it needs.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench lint format vectors clean micropython-vm firmware-build install

# PIP: setuptools' notices about editable installs are not for the person running make demo.
PIP := PYTHONWARNINGS=ignore $(BIN)/python -m pip install --quiet

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(PIP) --upgrade pip
	$(PIP) -e '.[dev]'
	$(PIP) --no-deps 'adafruit-circuitpython-pioasm==1.3.*'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m rig.demo

# `rig` on the PATH: a link to the venv's command in BINDIR (on most systems already on PATH).
BINDIR ?= $(HOME)/.local/bin
install: $(STAMP)
	mkdir -p $(BINDIR)
	ln -sf $(CURDIR)/$(BIN)/rig $(BINDIR)/rig
	@echo "linked $(BINDIR)/rig -> $(CURDIR)/$(BIN)/rig"
	@case ":$$PATH:" in *":$(BINDIR):"*) ;; *) echo "add $(BINDIR) to PATH (e.g. in ~/.profile: export PATH=\"$(BINDIR):\$$PATH\") to run rig";; esac

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/lint-imports

# The MicroPython VM the firmware tests run in (node + npm, project-local node_modules).
MPY_VM := node_modules/@micropython/micropython-webassembly-pyscript/package.json
$(MPY_VM):
	npm install --no-save --no-package-lock --prefix . @micropython/micropython-webassembly-pyscript@1.27.0

micropython-vm: $(MPY_VM)

firmware-build: $(STAMP)
	$(BIN)/rig firmware build --out build/firmware

test: lint micropython-vm
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	@for b in benchmarks/bench_*.py; do echo "# $$b"; $(BIN)/python $$b || exit 1; done

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

vectors: $(STAMP)
	$(BIN)/python -m firmware_protocol.vectors --write

clean:
	rm -rf $(VENV) .pytest_cache node_modules
