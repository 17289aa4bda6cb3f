# garnet: two commands do everything on a fresh machine.
#   make reproduce   execute every notebook in order with papermill (PROFILE=cpu by default)
#   make test        unit tests + nbval notebook tests under the smoke profile
SHELL := /bin/bash
.SHELLFLAGS := -eu -o pipefail -c
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PROFILE ?= cpu
ALL_NOTEBOOKS := $(sort $(wildcard notebooks/[0-9][0-9]_*.ipynb))
# The study of more training (issue 30) is executed by `make longer`, not by `make reproduce`: hours, not minutes.
LONGER := notebooks/09_longer_training.ipynb
NOTEBOOKS := $(filter-out $(LONGER),$(ALL_NOTEBOOKS))
KERNEL := garnet
STAMP := $(VENV)/.installed

.PHONY: env reproduce longer test unit unit-noamx nbtest sync lab bench clean-cache system-libs estimate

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
	$(MAKE) lab-config
	touch $(STAMP)

# Each notebook is a pair: notebooks/NN_name.ipynb (with the outputs of the last cpu run) and
# notebooks/NN_name.py (jupytext percent format, the same cells as text). JupyterLab saves both;
# `make sync` brings a pair back in line after one side was edited elsewhere (the newer one wins).
sync: env
	$(VENV)/bin/jupytext --sync $(ALL_NOTEBOOKS)

# The cpu profile executes the committed notebooks in place (outputs are the latest run);
# any other profile writes executed copies to build/<profile>/ (git-ignored), and its figures, tables
# and run costs to build/<profile>/figures/ (GARNET_FIGURES), so figures/ keeps the cpu run's. The profile reaches
# the notebooks through GARNET_PROFILE, not `papermill -p`: an injected-parameters cell would be
# committed and would then override the smoke profile of the nbval tests. Figures are saved under
# figures/ and shown inline (garnet_lib.viz.save); Agg keeps the saved files byte-stable.
reproduce: env sync
	@for nb in $(NOTEBOOKS); do \
		if [ "$(PROFILE)" = cpu ]; then out=$$nb; figs=$(CURDIR)/figures; \
		else mkdir -p build/$(PROFILE); out=build/$(PROFILE)/$$(basename $$nb); figs=$(CURDIR)/build/$(PROFILE)/figures; fi; \
		echo "== $$nb ($(PROFILE)) -> $$out"; \
		GARNET_PROFILE=$(PROFILE) GARNET_FIGURES=$$figs MPLBACKEND=Agg $(PY) -m papermill --kernel $(KERNEL) $$nb $$out \
			|| { echo "== $$nb failed: the notebooks after it were not run"; exit 1; }; \
		if [ "$$out" = "$$nb" ]; then $(VENV)/bin/jupytext --sync $$nb >/dev/null; fi; \
	done
	@if [ "$(PROFILE)" = cpu ]; then $(PY) -m garnet_lib.estimate --compare && $(PY) -m garnet_lib.readme; fi

# Notebook 09 (ours, LSM and LSM + depth trained until they plateau, at most 8x notebook 03's length), in
# place on the cpu profile (build/<profile>/ otherwise), after notebook 03. Resumable: LONGER_SECONDS=3600 stops
# after the chunk that crosses an hour, and the next `make longer` goes on from the last check.
SECONDS_ARG := $(if $(LONGER_SECONDS),-p SECONDS $(LONGER_SECONDS),)
longer: env sync
	@if [ "$(PROFILE)" = cpu ]; then out=$(LONGER); figs=$(CURDIR)/figures; \
	else mkdir -p build/$(PROFILE); out=build/$(PROFILE)/$$(basename $(LONGER)); figs=$(CURDIR)/build/$(PROFILE)/figures; fi; \
	echo "== $(LONGER) ($(PROFILE)) -> $$out"; \
	GARNET_PROFILE=$(PROFILE) GARNET_FIGURES=$$figs MPLBACKEND=Agg $(PY) -m papermill --kernel $(KERNEL) $(SECONDS_ARG) $(LONGER) $$out; \
	if [ "$$out" = "$(LONGER)" ]; then $(VENV)/bin/jupytext --sync $(LONGER) >/dev/null; fi

# README.md's results section, rewritten from figures/*.csv (the cpu run's); --check fails when stale.
.PHONY: readme
readme: env
	$(PY) -m garnet_lib.estimate --compare
	$(PY) -m garnet_lib.readme

test: env unit nbtest lab-check

unit: env
	$(PY) -m pytest tests -q

# The unit tests as on a CPU without AMX, AVX-512 or native bf16 (an AMD CPU with AVX2 only), on any
# machine: oneDNN, ATen and numpy are capped at AVX2 by their own switches, and the workbook's
# precision choice (garnet_lib.utils.bf16_supported) follows them, so every "auto" run is fp32.
NOAMX := ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2 NPY_DISABLE_CPU_FEATURES="X86_V4 AVX512_ICL AVX512_SPR"
unit-noamx: env
	$(NOAMX) $(PY) -m pytest tests -q

# What `make reproduce PROFILE=$(PROFILE)` will cost on this machine, before it starts: times a few
# iterations of each model, a few scenes of data generation and a few batches of loading here, and
# prints each notebook's expected wall time from the recorded counts (figures/run_costs.csv and the
# training tables of the profile's figure folder, as `make reproduce` writes them). Takes a minute or
# two; writes nothing, unless SAVE=PATH names a CSV for its rows (the README sets figures/estimate.csv,
# saved before the recorded run, beside that run; figures/estimate_on_<kind>.csv, one made on a CPU kind
# that no recorded run used, as that kind's estimated costs).
estimate: env
	@if [ "$(PROFILE)" = cpu ]; then figs=$(CURDIR)/figures; else figs=$(CURDIR)/build/$(PROFILE)/figures; fi; \
		GARNET_FIGURES=$$figs $(PY) -m garnet_lib.estimate --profile $(PROFILE) $(if $(SAVE),--save $(SAVE))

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

.PHONY: lab-config lab-check
LAB_APP := $(VENV)/share/jupyter/lab

# JupyterLab opens without prompts; idempotent, writes only inside $(VENV).
# - dash (pulled in by open3d) drops an unbuilt *source* extension into the app dir
#   (lab/extensions/dash-jupyterlab.tgz), so every start asks "Build Recommended" (a rebuild needs
#   node and would replace the prebuilt JupyterLab). Removing the tarball is what
#   `jupyter labextension uninstall --no-build @plotly/dash-jupyterlab` does, without needing node;
#   `jupyter labextension disable` does not help (the build check still counts it).
# - fetchNews "false" (an overrides.d file: defaults for this venv, user settings still win) stops
#   the "official Jupyter news" prompt and every request to the news/update feed.
lab-config:
	@test -d $(LAB_APP)/static || { echo "lab-config: no JupyterLab in $(VENV) (run make env)"; exit 1; }
	@for f in $(LAB_APP)/extensions/dash-jupyterlab*.tgz; do \
		if [ -e "$$f" ]; then echo "lab-config: removing unbuilt source extension $$f"; rm -f "$$f"; fi; done
	@mkdir -p $(LAB_APP)/settings/overrides.d
	@echo '{"@jupyterlab/apputils-extension:notification": {"fetchNews": "false", "checkForUpdates": false}}' \
		> $(LAB_APP)/settings/overrides.d/garnet.json

# As root (a container, these machines) Jupyter refuses to start without --allow-root.
lab: env lab-config
	$(VENV)/bin/jupyter lab $$(if [ "$$(id -u)" = 0 ]; then echo --allow-root; fi) notebooks

# Opens every notebook in headless Chromium through a throw-away JupyterLab and fails on a page
# without figures, with a dead widget or with a dialog; then runs notebook 02 (smoke, in a copy) as a
# reader does, Kernel > Restart Kernel and Run All Cells and Ctrl+S, through Playwright, and checks the
# saved file and its jupytext pair; screenshots in build/lab-check/.
lab-check: env lab-config
	$(PY) tools/lab_check.py

# Empties the caches: .cache/ and build/ here, and where $GARNET_CACHE moves the cache, its data,
# checkpoints and evaluation results (only those three folders: the variable may name a shared parent).
clean-cache:
	rm -rf .cache build
	@if [ -n "$${GARNET_CACHE:-}" ]; then echo "rm -rf $$GARNET_CACHE/{data,checkpoints,results}"; \
		rm -rf "$$GARNET_CACHE/data" "$$GARNET_CACHE/checkpoints" "$$GARNET_CACHE/results"; fi
