# Two entry points for a fresh Debian machine: `make demo` and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.ugrt-installed

.PHONY: demo test bench setup clean libusb

$(PY):
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

# Open3D needs libusb-1.0 at import time; install it with apt when missing.
libusb:
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  if [ "$$(id -u)" = "0" ]; then \
	    echo "installing libusb-1.0-0 (Open3D needs it)"; \
	    (apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1 || \
	     (apt-get update -qq >/dev/null && apt-get install -y -qq libusb-1.0-0 >/dev/null)); \
	  else \
	    echo "error: Open3D needs the Debian package libusb-1.0-0: run 'sudo apt-get install libusb-1.0-0'" >&2; exit 1; \
	  fi; \
	fi

$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet -e '.[test,bench]'
	touch $(STAMP)

# Byte-compile the package once: with PYTHONDONTWRITEBYTECODE set (as on CI) every command would
# otherwise compile ugrt's sources at start-up (~0.1-0.2 s of each `ugrt` call).
setup: libusb $(STAMP)
	@$(PY) -m compileall -q calib registration localize robot datasets >/dev/null

demo: setup
	$(VENV)/bin/ugrt demo --out demo-out

test: setup
	$(PY) -m pytest -q -p no:cacheprovider tests

bench: setup
	for b in bench/*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) demo-out build *.egg-info
