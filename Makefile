# calyxcheck — the two commands:
#   make demo   set up, generate the synthetic demo cohort, run the whole pipeline
#   make test   set up if needed, run the test suite
# Set-up is idempotent: .venv is created once and reinstalled only when pyproject.toml changes.

PYTHON   ?= python3
VENV     := .venv
BIN      := $(VENV)/bin
STAMP    := $(VENV)/.installed
CORES    ?= 2
DEMO_DIR ?= data/demo
DEMO_OUT ?= results/demo
SEED     ?= 7

.PHONY: demo test setup system-deps lint clean-demo

setup: $(STAMP)

# System libraries that pip cannot provide: open3d needs libusb-1.0 to import.
system-deps:
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing libusb-1.0-0 (needed by open3d)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0; \
	  else \
	    echo "error: open3d needs the system library libusb-1.0; install it, e.g." >&2; \
	    echo "  sudo apt-get install libusb-1.0-0      (Debian/Ubuntu)" >&2; \
	    echo "  sudo dnf install libusb1               (Fedora/RHEL)" >&2; \
	    exit 1; \
	  fi; \
	fi

$(STAMP): pyproject.toml | system-deps
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# torch is pinned to 2.13.0 (CPU build); pip takes it from the local wheel where one is provided
	$(BIN)/pip install --quiet -e '.[test]'
	@touch $@

$(DEMO_DIR)/config.yaml: | $(STAMP)
	$(BIN)/calyxcheck synth --preset demo --seed $(SEED) --out $(DEMO_DIR) --results $(abspath $(DEMO_OUT))

demo: $(STAMP) system-deps $(DEMO_DIR)/config.yaml
	$(BIN)/snakemake --cores $(CORES) --configfile $(DEMO_DIR)/config.yaml
	@echo
	@echo "demo cohort:   $(DEMO_DIR)   (contact sheet: $(DEMO_DIR)/contact_sheet.png)"
	@echo "results:       $(DEMO_OUT)"

test: $(STAMP) system-deps
	$(BIN)/pytest -q

lint: $(STAMP)
	$(BIN)/snakemake --lint --configfile $(DEMO_DIR)/config.yaml

clean-demo:
	rm -rf $(DEMO_DIR) $(DEMO_OUT)
