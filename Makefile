# Two entry points on a fresh machine: `make book` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
export MILO_PRESET ?= smoke
export PYDEVD_DISABLE_FILE_VALIDATION = 1

.PHONY: install book test test-avx2 unit notebooks book-check render-check tabular-results kernel-results offline-rl-results penalty-results datasets clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

# torch==2.13.0 first: on this machine pip takes the CPU wheel on disk instead of
# a several-GB CUDA download; the project's torch>=2.1 is then already satisfied, and uv keeps it.
# uv installs the rest (the same versions pip resolves, measured: 15 s against about 8 min);
# pip is the fallback where uv cannot be installed.
$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet "torch==2.13.0" || $(PY) -m pip install --quiet "torch>=2.1"
	$(PY) -m pip install --quiet uv && $(PY) -m uv pip install --python $(PY) --quiet -e ".[book,dev,minari,cluster]" \
	    || $(PY) -m pip install --quiet -e ".[book,dev,minari,cluster]"
	$(PY) -m ipykernel install --sys-prefix --name python3 >/dev/null
	touch $(STAMP)

install: $(STAMP)

# Rendered book, notebooks executed (smoke preset unless MILO_PRESET says otherwise).
book: install
	MILO_BOOK_BUILD=1 $(VENV)/bin/jupyter-book build . --all -W -n --keep-going
	@echo "Book: _build/html/index.html"

# Unit tests: one pytest worker per core (pytest-xdist), each file's tests on one worker, so that a
# module's fixtures are built once.  The notebooks run one at a time: their long cells already use
# every core, and two at once took longer than both in turn (measured: 836 s against about 700 s).
XDIST ?= -n auto --dist loadfile

unit: install
	$(PY) -m pytest tests -q $(XDIST) --durations=15

# Every notebook executed in a fresh kernel; --nbval-lax checks that no cell fails.
notebooks: install
	$(PY) -m pytest --nbval-lax --nbval-current-env --nbval-cell-timeout=900 -p no:cacheprovider book -q --durations=15

# Structure check without execution, warnings as errors: a broken cross-reference,
# missing file or bad toc fails here.
# Without execution there are no glued numbers and no output figures, so exactly those two
# warning types are silenced here; tests/test_repo.py checks that every glue key and figure
# reference is defined in its notebook.  (The generated config sits beside _config.yml
# because its paths are relative to it.)
book-check: install
	sed -e 's/^  execute_notebooks: .*/  execute_notebooks: "off"/' \
	    -e 's/^    suppress_warnings: \[/    suppress_warnings: ["mystnb.glue", "ref.numref", /' \
	    _config.yml > .config_noexec.yml
	$(VENV)/bin/jupyter-book build . --config .config_noexec.yml --path-output _build/check \
	    --all -W -n --keep-going; status=$$?; rm -f .config_noexec.yml; exit $$status

test: unit notebooks book-check

# `make test` as a CPU without AVX-512, AMX or fast bfloat16 (an AMD EPYC, say) runs it: float32
# ensembles, and torch, oneDNN, MKL, OpenBLAS and NumPy held to their AVX2 code paths.  Run it
# on a fresh clone beside `make test` before committing a chapter change.  torch.compile gets a
# cache of its own: its default cache does not key kernels by ATEN_CPU_CAPABILITY, and a kernel
# compiled for AVX-512 and reused under avx2 computes half its elements wrong (measured).
AVX2_ENV := MILO_PRECISION=float32 ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 \
            MKL_ENABLE_INSTRUCTIONS=AVX2 OPENBLAS_CORETYPE=Haswell \
            NPY_DISABLE_CPU_FEATURES="X86_V4 AVX512_ICL AVX512_SPR" \
            TORCHINDUCTOR_CACHE_DIR=$(CURDIR)/$(VENV)/torchinductor-avx2
test-avx2: install
	env $(AVX2_ENV) $(MAKE) test

# Headless Chromium over the built book (run `make book` first); not part of CI.
render-check: install
	command -v chromium >/dev/null && command -v chromedriver >/dev/null || \
	    (apt-get update && apt-get install -y chromium chromium-driver)
	$(PY) -m pip install --quiet -e ".[render]"
	$(PY) tests/render_check.py _build/html _build/screenshots

# The committed tabular results of a preset (the map: about 16 min on one core): make tabular-results MILO_PRESET=cpu
tabular-results: install
	$(PY) data_scripts/tabular_experiments.py --preset $(MILO_PRESET) --out results/tabular/$(MILO_PRESET).json
	$(PY) data_scripts/tabular_map.py --preset $(MILO_PRESET) --out results/tabular/map_$(MILO_PRESET).json

# The committed kernel-chapter results (about an hour on 2 cores): make kernel-results MILO_PRESET=cpu
kernel-results: install
	$(PY) data_scripts/kernel_experiments.py --preset $(MILO_PRESET) --out results/kernel/$(MILO_PRESET).json

# The offline-RL chapter's pendulum runs (about 20 min on 2 cores): make offline-rl-results MILO_PRESET=cpu
offline-rl-results: install
	$(PY) data_scripts/pendulum_offline_rl.py --preset $(MILO_PRESET) --out results/offline_rl/pendulum_$(MILO_PRESET).json

# The penalty-in-practice runs (the KNR and GP chapters' MILO with its penalty kept, and MILO-GP
# without b, 54 min on one core of a 2-core AMD machine beside two other runs; then the practical
# chapter's MILO with its penalty kept): make penalty-results MILO_PRESET=cpu
penalty-results: install
	$(PY) data_scripts/penalty_in_practice.py --preset $(MILO_PRESET) --out results/penalty/$(MILO_PRESET).json
	$(PY) data_scripts/penalty_ensemble.py --preset $(MILO_PRESET) --out results/penalty/ensemble_$(MILO_PRESET).json

# The MuJoCo expert pools and offline datasets of every task, from the committed policies:
# make datasets MILO_PRESET=cpu   (1M transitions per dataset; smoke: 10 000)
datasets: install
	$(PY) data_scripts/make_datasets.py --task all --preset $(MILO_PRESET)

clean:
	rm -rf _build
