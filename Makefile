# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
STAMP  := $(VENV)/.installed
DEV    := $(VENV)/.installed-dev
HF     := $(VENV)/.installed-hf
OUT    ?= demo_out

.PHONY: install demo test test-quick golden bench lint clean reproduction reproduction-vit reproduction-avx reproduction-avx-world reproduction-avx-aten reproduction-worlds budgets

# constraints.txt pins the exact tested versions; pyproject.toml keeps loose ranges. pip
# byte-compiles what it installs (about half of a fresh install's time): kept, since a shell with
# PYTHONDONTWRITEBYTECODE=1 (this one's) never writes the .pyc files later, and then every test
# process compiles torch again (measured: the suite 705 -> 887 s without them).
# The demo needs the package only; the tests add the dev tools (pytest, pytest-xdist, ...) and the
# hf extra (transformers), whose depth networks the tests build as tiny random models, and the
# deploy extra (onnx, onnxruntime, onnxscript), which the export tests run.
$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	# CPU build of torch from the local wheel cache first, so nothing pulls a CUDA build.
	$(PIP) install -q -c constraints.txt torch
	$(PIP) install -q -c constraints.txt -e .
	touch $(STAMP)

$(DEV): $(STAMP)
	$(PIP) install -q -c constraints.txt -e ".[dev,hf,deploy]"
	touch $(DEV)

# the hf extra alone (transformers): what --mde-arch vit-dpt and the transformers family need
$(HF): $(STAMP)
	$(PIP) install -q -c constraints.txt -e ".[hf]"
	touch $(HF)

install: $(STAMP)

# Timed from the start, so a fresh clone's wall time includes the installation.
demo:
	@start=$$(date +%s); \
	$(MAKE) --no-print-directory install && \
	$(VENV)/bin/dsdtool demo --out $(OUT) && \
	echo "make demo: $$(( $$(date +%s) - start )) s wall, installation included"

# Two workers on a 2-core machine (pytest-xdist; each test module stays on one worker, so its
# module fixtures are built once; the session set-ups of tests/_helpers/sessions.py are built
# once for both); modules are handed out longest first (tests/conftest.py: LONGEST_FIRST), and
# the 25 slowest tests are listed at the end. The suite keeps every library single-threaded.
PYTEST_XDIST := -n auto --dist loadscope --no-loadscope-reorder
# The suite's own processes write .pyc files where the shell says not to (PYTHONDONTWRITEBYTECODE=1,
# as this machine's): its CLI subprocesses then compile dsdtool and the tests' helpers once, not each.
TEST_ENV := PYTHONDONTWRITEBYTECODE=

test: $(DEV)
	$(TEST_ENV) $(PY) -m pytest tests $(PYTEST_XDIST) --durations=25

# The inner loop: everything but the tests marked slow.
test-quick: $(DEV)
	$(TEST_ENV) $(PY) -m pytest tests $(PYTEST_XDIST) -m "not slow" --durations=10

# Rewrite the golden AUROCs of tests/detectors after an intended change (review the diff).
golden: $(DEV)
	$(PY) -m pytest tests/detectors/golden/write_golden.py

bench: $(DEV)
	$(PY) bench/run_all.py

# docs/reproduction.md: the bench size over seeds 0, 1, 2 sharing one world (~1.5-2 h on 2 cores;
# it resumes where it stopped), then the tables; with the machine-to-machine section when
# reproduction-avx has run
reproduction: $(STAMP)
	$(PY) -m dsdtool.benchmark.reproduction --out repro_out --seeds 0,1,2 --size bench \
		$(if $(wildcard repro_out_avx/seed0/summary.json),--compare repro_out_avx) \
		$(if $(wildcard repro_out_avx_world/seed0/summary.json),--compare repro_out_avx_world) \
		$(if $(wildcard repro_out_avx_aten/seed0/summary.json),--compare repro_out_avx_aten)

# docs/reproduction.md's second network: the bench on the small ViT + DPT (train-mde --arch vit-dpt),
# one seed with its own MDE, calibration and caches (~50 min on 2 cores); a block of its own in the page
reproduction-vit: $(HF)
	$(PY) -m dsdtool.benchmark.reproduction --out repro_out_vit --seeds 0 --size bench --mde-arch vit-dpt

# the machine-to-machine check on one machine: seed 0's detectors retrained and rescored under an
# AVX-only CPU's kernels on reproduction's world (~1 h more on 2 cores), set against its intervals
reproduction-avx: $(STAMP)
	$(PY) -m dsdtool.benchmark.reproduction --out repro_out_avx --seeds 0 --size bench --run-only --arithmetic avx \
		--world-dir repro_out/world
	$(MAKE) reproduction

# the same with a world of its own (calibration, splits, MDE) under those kernels: the whole
# pipeline's machine-to-machine spread (~1.3 h more on 2 cores: the world 23 min, the seed 54)
reproduction-avx-world: $(STAMP)
	$(PY) -m dsdtool.benchmark.reproduction --out repro_out_avx_world --seeds 0 --size bench --run-only --arithmetic avx
	$(MAKE) reproduction

# vae again under ATen's default loops too (avx leaves its training bit for bit unchanged; ~2 min)
reproduction-avx-aten: $(STAMP)
	$(PY) -m dsdtool.benchmark.reproduction --out repro_out_avx_aten --seeds 0 --size bench --run-only --arithmetic avx-aten \
		--detectors vae --world-dir repro_out/world
	$(MAKE) reproduction

# docs/reproduction-worlds.md: seeds 0-4 each on a world of its own (data, MDE, calibration;
# world seed = the seed), so the run intervals cover another world too (~3.5 h on 2 cores: 11-19 min
# a world and 22-44 min a seed; it resumes); with the whole pipeline's machine-to-machine section
# when reproduction-avx-world has run (a world of seed 0 under other kernels)
reproduction-worlds: $(STAMP)
	$(PY) -m dsdtool.benchmark.reproduction --out repro_out_worlds --seeds 0,1,2,3,4 --size bench --own-worlds \
		--doc docs/reproduction-worlds.md \
		$(if $(wildcard repro_out_avx_world/seed0/summary.json),--compare repro_out_avx_world)

# docs/reproduction.md, "Budget curves": every detector of the paper's table at x1 / x3 / x10 its bench
# preset's length (the I2I also at ngf 8 / 16 / 32) on a validation shift no table uses, on
# reproduction's world (~4 h on 2 cores; it resumes where it stopped). A part:
# make budgets BUDGETS_ARGS="--detectors ssd,ts --lengths 1,3"
budgets: $(STAMP)
	$(PY) -m dsdtool.benchmark.budgets --world-dir repro_out/world --size bench --out budgets_out --seeds 0 $(BUDGETS_ARGS)

lint: $(DEV)
	$(VENV)/bin/ruff check dsdtool tests bench

clean:
	rm -rf $(VENV) $(OUT) repro_out repro_out_avx repro_out_avx_world repro_out_avx_aten budgets_out bench/out .pytest_cache
