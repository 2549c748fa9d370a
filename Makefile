# The two quick-start commands (see README.md):
#   make demo   set up .venv and calibrate the bundled phantom study
#   make test   set up .venv with the test extras and run ruff, mypy and pytest
# and, to open the notebooks:
#   make notebooks   set up .venv with the notebooks extra and start JupyterLab on notebooks/
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
DEMO_STUDY := data/phantom_synth/study
DEMO_OUT := out/demo

.PHONY: demo test notebooks venv clean vulkan

$(BIN)/python:
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info < (3, 11))' || \
	  { echo "needlect needs Python >= 3.11; run e.g. 'make PYTHON=python3.12 ...'" >&2; exit 1; }
	$(PYTHON) -m venv $(VENV)

# An editable install leaves needlect's bytecode to be compiled on first import, which a shell
# with PYTHONDONTWRITEBYTECODE then repeats in every process (a tenth of a second each): compile
# it once here, as pip does for a regular install.
$(VENV)/.installed-run: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e .
	$(BIN)/python -m compileall -q needlect
	touch $@

$(VENV)/.installed-test: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[test]'
	$(BIN)/python -m compileall -q needlect
	touch $@ $(VENV)/.installed-run

$(VENV)/.installed-notebooks: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[notebooks]'
	$(BIN)/python -m compileall -q needlect
	touch $@ $(VENV)/.installed-run

venv: $(VENV)/.installed-run

demo: $(VENV)/.installed-run
	$(BIN)/needlect calibrate $(DEMO_STUDY) --out $(DEMO_OUT) --rrd $(DEMO_OUT)/calibration.rrd
	@echo
	@echo "Next:"
	@printf '  %-46s # %s\n' \
	  "$(BIN)/rerun $(DEMO_OUT)/calibration.rrd" "open the recording in Rerun's viewer" \
	  "source $(BIN)/activate" "put needlect on PATH in this shell" \
	  "needlect inspect YOUR_EXPORT" "the CT series of your own scans" \
	  "needlect calibrate YOUR_EXPORT" "after writing its study.toml (README: A study)"

# needlect snapshot (tests/outputs/test_snapshot.py) renders with rerun's viewer on Vulkan; without
# a GPU that is Mesa's software driver. Installed here when running as root and missing; never
# fails: without root or apt the snapshot tests skip and say why.
vulkan:
	@if ! ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1 && [ "$$(id -u)" = 0 ] && \
	  command -v apt-get >/dev/null 2>&1; then \
	  echo "installing mesa-vulkan-drivers (software Vulkan for the snapshot tests)"; \
	  export DEBIAN_FRONTEND=noninteractive; \
	  apt-get install -y -qq mesa-vulkan-drivers >/dev/null 2>&1 || \
	  { apt-get update -qq >/dev/null 2>&1 && apt-get install -y -qq mesa-vulkan-drivers >/dev/null; } || \
	  echo "could not install mesa-vulkan-drivers: the snapshot tests will skip" >&2; \
	fi

test: $(VENV)/.installed-test vulkan
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/pytest

# JupyterLab on notebooks/ with .venv's Python as the kernel. It prints the URL to open (with its
# token) and opens a browser where it can; stop it with Ctrl-C. On a machine reached over SSH:
#   make notebooks JUPYTER_ARGS=--no-browser     (on the remote machine)
#   ssh -N -L 8888:localhost:8888 HOST           (on yours), then open the printed URL there
JUPYTER_ARGS ?=
notebooks: $(VENV)/.installed-notebooks
	@echo "JupyterLab on notebooks/: open the http://localhost:8888/lab?token=... URL printed below"
	@echo "(over SSH: make notebooks JUPYTER_ARGS=--no-browser, and ssh -N -L 8888:localhost:8888 HOST)"
	$(BIN)/jupyter lab --notebook-dir=notebooks $(JUPYTER_ARGS)

clean:
	rm -rf $(VENV) out .pytest_cache .mypy_cache .ruff_cache
