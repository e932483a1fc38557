# The two commands of the README: `make demo` and `make test`. Both create .venv on first use.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
# The CPU build of PyTorch. For a CUDA build: make test TORCH_SPEC="torch --index-url https://download.pytorch.org/whl/cu124"
TORCH_SPEC ?= torch==2.13.0
EXTRAS ?= dev
STAMP := $(VENV)/.installed-$(EXTRAS)

.PHONY: demo test bench docs venv sysdeps clean

venv: $(STAMP)

# open3d (the simulator's ray caster) needs Debian's libusb-1.0-0 at import time.
sysdeps:
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing libusb-1.0-0 for open3d"; \
	    (apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1 || (apt-get update -qq && apt-get install -y -qq libusb-1.0-0 >/dev/null)) \
	      || echo "warning: could not install libusb-1.0-0; simulator tests will skip"; \
	  else echo "warning: libusb-1.0-0 missing (open3d needs it); install it with your package manager"; fi; \
	fi

$(STAMP): pyproject.toml
	@$(MAKE) --no-print-directory sysdeps
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q $(TORCH_SPEC)
	$(PIP) install -q -e '.[$(EXTRAS)]'
	touch $@

test: $(STAMP)
	$(PY) -m pytest -q

# Lane-stable driving with a LiDAR failure every 50 m under the three fusions, with a report.
demo: $(STAMP)
	$(VENV)/bin/lidarnav demo --out demo-report

bench: $(STAMP)
	$(PY) benchmarks/sparse.py --json bench-results/sparse.json

# docs/cli.md from the argparse parsers (tests/test_cli_docs.py fails when it is stale).
docs: $(STAMP)
	$(PY) scripts/cli_docs.py

clean:
	rm -rf $(VENV) bench-results
