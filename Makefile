# The two commands of the README: `make demo` (simulate a 10 m walk test and process it) and `make test`
# (the test suite, then the quick benchmark suite into out/bench-quick).
# Both do all set-up on a fresh machine: the system library libusb-1.0-0 (needed by open3d), a virtual
# environment in .venv and the Python dependencies at the tested versions (configs/constraints.txt; setup.cfg
# holds the ranges koopgait accepts). `make demo` installs the package alone, `make test` adds the train
# extra (torch) and the test extra.

PYTHON ?= python3
VENV ?= .venv
OUT ?= out/demo
BIN := $(VENV)/bin
CONSTRAINTS := configs/constraints.txt
PIP := $(BIN)/pip install -q -c $(CONSTRAINTS)

.PHONY: setup demo test clean

setup: $(VENV)/.installed

$(VENV)/.created:
	@if ! /sbin/ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  echo "installing the system library libusb-1.0-0"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=; elif command -v sudo >/dev/null; then SUDO=sudo; else \
	    echo "koopgait needs libusb-1.0-0: run 'apt-get install libusb-1.0-0' as root" >&2; exit 1; fi; \
	  $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null; fi
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	touch $@

$(VENV)/.installed: $(VENV)/.created setup.cfg pyproject.toml $(CONSTRAINTS)
	$(PIP) -e .
	touch $@

$(VENV)/.test-installed: $(VENV)/.installed
	$(PIP) -e '.[train,test]'
	touch $@

demo: setup
	$(BIN)/koopgait simulate --test 10mwt --participant 1 --seed 0 --out $(OUT)/recording --overwrite
	$(BIN)/koopgait inspect $(OUT)/recording --figure $(OUT)/overview.png
	$(BIN)/koopgait run $(OUT)/recording --out $(OUT)/run
	$(BIN)/koopgait evaluate $(OUT)/run --truth $(OUT)/recording --json $(OUT)/run/evaluation.json
	@echo "demo output: $(OUT)/recording (simulated recording), $(OUT)/overview.png, $(OUT)/run (stage artifacts, config, log, evaluation.json)"

# The test-only pykoopman cross-check (tests/learning/test_pykoopman_crosscheck.py): every pykoopman release
# pins numpy <= 1.26, scipy <= 1.11.2 and torch 2.1, so it goes in without its declared dependencies and
# these beside the current ones (pip reports the pins as conflicts; the cross-check passes with these).
CROSSCHECK := scikit-learn==1.9.1 pydmd==2025.8.1 derivative==0.6.3 optht==0.2.0 prettytable==3.19.0 lightning==2.6.6

$(VENV)/.crosscheck: $(VENV)/.test-installed
	$(BIN)/pip install -q --no-deps pykoopman==1.2.1
	$(PIP) $(CROSSCHECK)
	touch $@

# The RTMPose detector's test (tests/perception/test_detector.py): rtmlib goes in without its declared
# dependencies, which would add opencv-python beside the OpenCV koopgait installs.
$(VENV)/.rtmpose: $(VENV)/.test-installed
	$(BIN)/pip install -q --no-deps rtmlib==0.0.16
	$(PIP) onnxruntime==1.30.0
	touch $@

test: $(VENV)/.test-installed $(VENV)/.crosscheck $(VENV)/.rtmpose
	@command -v chromium >/dev/null || { echo "installing chromium (the report test renders report.html)"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi; \
	  $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq chromium >/dev/null; }
	$(BIN)/python -m pytest -q
	$(BIN)/koopgait bench --quick --out out/bench-quick

clean:
	rm -rf $(VENV) out .pytest_cache
