# garnet: two commands do everything on a fresh machine.
#   make reproduce   execute every notebook in order with papermill (PROFILE=cpu by default)
#   make test        unit tests + nbval notebook tests under the smoke profile
SHELL := /bin/bash
.SHELLFLAGS := -eu -o pipefail -c
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PROFILE ?= cpu
NOTEBOOKS := $(sort $(wildcard notebooks/[0-9][0-9]_*.ipynb))
KERNEL := garnet
STAMP := $(VENV)/.installed

.PHONY: env reproduce test unit nbtest lab bench clean-cache system-libs

env: $(STAMP)

# Debian libraries that `import open3d` needs; installed only when missing.
system-libs:
	@libs="$$(ldconfig -p)"; \
	if ! grep -q libusb-1.0.so.0 <<< "$$libs" || ! grep -q libgomp.so.1 <<< "$$libs"; then \
		echo "installing libusb-1.0-0 and libgomp1 (needed by open3d)"; \
		if [ "$$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi; \
		$$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq libusb-1.0-0 libgomp1; \
	fi

$(STAMP): environment.txt pyproject.toml | system-libs
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r environment.txt
	$(PY) -m pip install -q --no-deps -e .
	$(PY) -m ipykernel install --sys-prefix --name $(KERNEL) --display-name "garnet (.venv)" >/dev/null
	$(PY) -c "import open3d, torch, garnet_lib; print('environment ready: torch', torch.__version__, 'open3d', open3d.__version__)"
	touch $(STAMP)

# The cpu profile executes the committed notebooks in place (outputs are the latest run);
# any other profile writes executed copies to build/<profile>/ (git-ignored). The profile reaches
# the notebooks through GARNET_PROFILE, not `papermill -p`: an injected-parameters cell would be
# committed and would then override the smoke profile of the nbval tests.
reproduce: env
	@for nb in $(NOTEBOOKS); do \
		if [ "$(PROFILE)" = cpu ]; then out=$$nb; else mkdir -p build/$(PROFILE); out=build/$(PROFILE)/$$(basename $$nb); fi; \
		echo "== $$nb ($(PROFILE)) -> $$out"; \
		GARNET_PROFILE=$(PROFILE) MPLBACKEND=Agg $(PY) -m papermill --kernel $(KERNEL) $$nb $$out; \
	done

test: env unit nbtest

unit: env
	$(PY) -m pytest tests -q

nbtest: env
	GARNET_PROFILE=smoke MPLBACKEND=Agg GARNET_FIGURES=$(CURDIR)/build/smoke-figures \
		$(PY) -m pytest --nbval-lax --nbval-kernel-name $(KERNEL) -p no:cacheprovider notebooks -q

# The render benchmark compares against Open3D's Filament renderer, which runs headless here only
# on software Vulkan (Debian's mesa-vulkan-drivers); installed when missing.
bench: env
	@if ! dpkg -s mesa-vulkan-drivers >/dev/null 2>&1; then \
		if [ "$$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi; \
		$$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq mesa-vulkan-drivers; fi
	@for b in tests/benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b; done

lab: env
	$(VENV)/bin/jupyter lab notebooks

clean-cache:
	rm -rf .cache build
