# The two commands of the README. Each one does its own set-up on a fresh machine.
#   make demo   synthetic recording -> every stage that exists -> report of what was made
#   make test   lint, type-check and the test suite
# Variables a user may override:
#   PYTHON       interpreter used to create .venv (>= 3.10)
#   TORCH_SPEC   torch requirement installed first, so that pip does not pull a multi-GB CUDA build on a CPU
#                machine (e.g. TORCH_SPEC="torch==2.13.0 --index-url https://download.pytorch.org/whl/cu124")
#   OPEN3D_SPEC  which open3d wheel (open3d-cpu is ~310 MB; open3d is the ~900 MB CUDA build)
#   DEMO_OUT     where `make demo` writes
PYTHON ?= python3
TORCH_SPEC ?= torch==2.13.0
OPEN3D_SPEC ?= open3d-cpu==0.20.0
VENV ?= .venv
DEMO_OUT ?= demo_out
PYTEST_ARGS ?=
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast lint typecheck pytest setup system-deps schemas bench clean lerobot-venv

setup: $(STAMP)

$(STAMP): pyproject.toml dynarend_data/geometry/_pullpush_c.c dynarend_data/model/_triplane_c.c dynarend_data/model/_attention_c.c
	@$(MAKE) --no-print-directory system-deps
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet $(TORCH_SPEC)
	$(BIN)/python -m pip install --quiet $(OPEN3D_SPEC)
	$(BIN)/python -m pip install --quiet -e '.[test,diffusers,train,ray,rerun,lerobot]'
	@touch $(STAMP)

# open3d's wheel links against the system library libusb-1.0; the inspect page is tested in headless Chromium.
# Install either when it is missing.
system-deps:
	@if command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1; then :; else \
	  echo "setup: chromium (the test suite opens the inspect page in it) is missing; installing it with apt-get"; \
	  SUDO=""; [ "$$(id -u)" = 0 ] || SUDO="sudo"; \
	  if command -v apt-get >/dev/null 2>&1; then \
	    $$SUDO apt-get update -qq && $$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null \
	      && echo "setup: installed chromium"; \
	  else echo "setup: no apt-get here: install chromium with your package manager (one test needs it)"; fi; \
	fi
	@if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then :; else \
	  echo "setup: libusb-1.0 (needed by open3d) is missing; installing it with apt-get"; \
	  SUDO=""; [ "$$(id -u)" = 0 ] || SUDO="sudo"; \
	  if command -v apt-get >/dev/null 2>&1; then \
	    $$SUDO apt-get update -qq && $$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null \
	      && echo "setup: installed libusb-1.0-0"; \
	  else echo "setup: no apt-get here: install libusb-1.0 with your package manager (open3d will not import)"; exit 1; fi; \
	fi

demo: $(STAMP)
	$(BIN)/dynarend demo --out $(DEMO_OUT) --overwrite

# LeRobot's own reader (lerobot-dataset 0.4.4) for the export test, in its own venv: it pins av<16, datasets<4.2,
# opencv<4.13 and needs a torchvision that imports, which the CPU torch of .venv has none of (ENV_FACTS), so it gets
# the registry's torch + torchvision (CUDA builds; they run on a CPU) and torchcodec (with the system's FFmpeg) to
# decode videos. A failed set-up leaves the test skipped, saying so; `make test` goes on.
LEROBOT_VENV ?= .venv-lerobot
LEROBOT_STAMP := $(LEROBOT_VENV)/.installed
lerobot-venv: $(LEROBOT_STAMP)

$(LEROBOT_STAMP):
	@if command -v ffmpeg >/dev/null 2>&1; then :; else \
	  SUDO=""; [ "$$(id -u)" = 0 ] || SUDO="sudo"; \
	  command -v apt-get >/dev/null 2>&1 && $$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq ffmpeg >/dev/null \
	    || echo "lerobot-venv: install FFmpeg (torchcodec needs its libraries)"; fi
	@test -x $(LEROBOT_VENV)/bin/python || $(PYTHON) -m venv $(LEROBOT_VENV)
	@( env -u PIP_FIND_LINKS PIP_CONFIG_FILE=/dev/null $(LEROBOT_VENV)/bin/python -m pip install --quiet \
	    "torch==2.13.0" "torchvision==0.28.0" "torchcodec" "lerobot-dataset==0.4.4" \
	  && touch $(LEROBOT_STAMP) ) || echo "lerobot-venv: set-up failed: tests/export/test_lerobot.py skips LeRobotDataset"

test: $(STAMP) $(LEROBOT_STAMP)
	$(BIN)/ruff check dynarend_data cli tests benchmarks
	$(BIN)/mypy
	$(BIN)/python -m pytest -n 2 $(PYTEST_ARGS)

# The unit part of the suite: in-process tests, no child process, Ray, browser, pty, whole job or training beyond
# a few steps (the split is made in tests/conftest.py; docs/design.md "Tests"). 679 tests in 70 s here (2 shared
# cores, load ~2; 142 s before the slow in-process tests were listed as integration). `make test` runs all 1321.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -n 2 -m unit $(PYTEST_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check dynarend_data cli tests benchmarks
	$(BIN)/ruff format --check dynarend_data cli tests benchmarks
	$(BIN)/mypy

schemas: $(STAMP)
	$(BIN)/python -m dynarend_data.schemas --write schemas

bench: $(STAMP)
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) $(LEROBOT_VENV) $(DEMO_OUT) .pytest_cache .mypy_cache .ruff_cache
