# Two entry points on a fresh machine: `make book` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
export MILO_PRESET ?= smoke
export PYDEVD_DISABLE_FILE_VALIDATION = 1

.PHONY: install book test unit notebooks book-check render-check tabular-results clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

# torch==2.13.0 first: on this machine pip takes the CPU wheel on disk instead of
# a several-GB CUDA download; the project's torch>=2.1 is then already satisfied.
$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet "torch==2.13.0" || $(PY) -m pip install --quiet "torch>=2.1"
	$(PY) -m pip install --quiet -e ".[book,dev]"
	$(PY) -m ipykernel install --sys-prefix --name python3 >/dev/null
	touch $(STAMP)

install: $(STAMP)

# Rendered book, notebooks executed (smoke preset unless MILO_PRESET says otherwise).
book: install
	$(VENV)/bin/jupyter-book build . --path-output . --all -W -n --keep-going
	@echo "open _build/html/index.html"

unit: install
	$(PY) -m pytest tests -q

notebooks: install
	$(PY) -m pytest --nbval-lax --nbval-current-env --nbval-cell-timeout=900 -p no:cacheprovider book -q

# Structure check: toc, cross-references and files, without executing.
book-check: install
	$(VENV)/bin/jupyter-book build . --path-output _build/check --all -W -n --keep-going \
	    --config _config.yml --toc _toc.yml --builder html -q 2>&1 | tee _build_check.log; \
	    status=$${PIPESTATUS[0]}; rm -f _build_check.log; exit $$status

test: unit notebooks book-check-noexec

book-check-noexec: install
	MILO_BOOK_EXECUTE=off $(VENV)/bin/jupyter-book build . --path-output _build/check --all -W -n --keep-going \
	    --config _config_noexec.yml

render-check: install
	$(PY) tools/render_check.py _build/html _build/screenshots

tabular-results: install
	$(PY) data_scripts/tabular_experiments.py --preset $(MILO_PRESET) --out results/tabular/$(MILO_PRESET).json

clean:
	rm -rf _build
