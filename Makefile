# Set-up is part of every target: a fresh machine needs only Python 3.11 and make.
VENV := .venv
PY := $(VENV)/bin/python

.PHONY: demo test test-serial test-fast lint bench towns policies dr-policies car-policies road-policies gap transfer perception table clean

$(VENV)/.installed: pyproject.toml constraints.txt
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e ".[dev]"
	touch $@

demo: $(VENV)/.installed
	$(VENV)/bin/snowlane demo

# two workers (pytest-xdist), each test file on one worker so its module fixtures are built once (tests/conftest.py
# groups them; test_finetune.py is dealt into two groups, its four repair runs were ~1 000 s on one worker):
# ~12 min on 2 quiet cores (session 30, a fresh clone on a quiet machine: 513 passed in 676 s; session 29, a one-thread
# niced training beside it: 509 in 1 312 s; plus ~3 min of install; the
# learning tests of identify, fine-tune and agents are most of it; the 25 slowest tests are listed at the end)
test: $(VENV)/.installed
	$(PY) -m pytest -q -n 2 --dist loadgroup --durations=25

# one process (~16 min here): for a debugger, or a machine where two workers do not fit
test-serial: $(VENV)/.installed
	$(PY) -m pytest -q

test-fast: $(VENV)/.installed
	$(PY) -m pytest -q -m "not slow"

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check src tests

bench: $(VENV)/.installed
	$(VENV)/bin/snowlane bench env --json
	$(VENV)/bin/snowlane bench perception --json
	$(VENV)/bin/snowlane bench hil --json

towns: $(VENV)/.installed
	$(VENV)/bin/snowlane towns --out runs/towns.png

policies: $(VENV)/.installed
	scripts/train_policies.sh

dr-policies: $(VENV)/.installed  # ar-rdpg-dr, ar-cadpg-dr, ar-rdpg-car-dr
	scripts/train_dr_policies.sh ar-rdpg ar-cadpg ar-rdpg-car

car-policies: $(VENV)/.installed  # ddpg-car, ar-rdpg-car: three seeds each through jetracer-stock with an action history, the best by validation
	scripts/train_car_policies.sh ddpg 0 & scripts/train_car_policies.sh ddpg 1 & wait
	scripts/train_car_policies.sh ddpg 2
	$(PY) scripts/ship_best_seed.py ddpg-car runs/train/ddpg-car-s0 runs/train/ddpg-car-s1 runs/train/ddpg-car-s2
	scripts/train_car_policies.sh ar-rdpg 0 & scripts/train_car_policies.sh ar-rdpg 1 & wait
	scripts/train_car_policies.sh ar-rdpg 2
	$(PY) scripts/ship_best_seed.py ar-rdpg-car runs/train/ar-rdpg-car-s0 runs/train/ar-rdpg-car-s1 runs/train/ar-rdpg-car-s2

road-policies: $(VENV)/.installed  # ar-cadpg-road: AR-CADPG with road-pretrained, fixed eyes; three seeds, the best by validation
	scripts/train_road_policies.sh 0 & scripts/train_road_policies.sh 1 & wait
	scripts/train_road_policies.sh 2
	$(PY) scripts/ship_best_seed.py ar-cadpg-road runs/train/ar-cadpg-road-s0 runs/train/ar-cadpg-road-s1 runs/train/ar-cadpg-road-s2

gap: $(VENV)/.installed
	scripts/reality_gap.sh 10
	POLICIES="ar-rdpg-dr ar-cadpg-dr" scripts/reality_gap.sh 10
	scripts/reality_ablation.sh 5
	$(PY) scripts/gap_table.py table runs/gap

transfer: $(VENV)/.installed
	scripts/transfer_data.sh 5

perception: $(VENV)/.installed
	scripts/train_perception.sh

table: $(VENV)/.installed
	$(VENV)/bin/snowlane table --out runs/table

clean:
	rm -rf $(VENV) runs
