# Set-up is part of every target: a fresh machine needs only Python 3.11 and make.
VENV := .venv
PY := $(VENV)/bin/python

.PHONY: demo test bench towns policies perception table clean

$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $@

demo: $(VENV)/.installed
	$(VENV)/bin/snowlane demo

test: $(VENV)/.installed
	$(PY) -m pytest -q

bench: $(VENV)/.installed
	$(VENV)/bin/snowlane bench env --json
	$(VENV)/bin/snowlane bench perception --json
	$(VENV)/bin/snowlane bench hil --json

towns: $(VENV)/.installed
	$(VENV)/bin/snowlane towns --out runs/towns.png

policies: $(VENV)/.installed
	scripts/train_policies.sh

perception: $(VENV)/.installed
	scripts/train_perception.sh

table: $(VENV)/.installed
	$(VENV)/bin/snowlane table --out runs/table

clean:
	rm -rf $(VENV) runs
