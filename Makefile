# Two entry points: `make demo` and `make test`. Both create .venv and install lightrig if needed.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench clean-venv node-readers blender browser

$(STAMP): pyproject.toml tests/node/package-lock.json
	@command -v $(PY) >/dev/null 2>&1 || { echo "error: $(PY) not found (Python 3.11+ is required; set PY=python3.x)"; exit 1; }
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	@$(MAKE) --no-print-directory node-readers
	@$(MAKE) --no-print-directory blender
	@$(MAKE) --no-print-directory browser
	@touch $(STAMP)

# Blender as a Python module, for the test that renders the documented world setup in Cycles. Best
# effort: bpy pins numpy<2 but runs with lightrig's numpy, so it goes in without its numpy pin; where
# it cannot install, that test is skipped with the reason.
BPY := bpy==5.0.1
blender:
	@$(BIN)/python -m pip install -q --no-deps '$(BPY)' cython zstandard requests certifi charset_normalizer idna urllib3 \
		|| echo "note: $(BPY) did not install here; tests/test_blender_world.py will be skipped"

# The independent readers the export tests use (npm's ktx-parse and the Khronos glTF-Validator),
# installed under tests/node; Node.js itself from Debian where it is missing.
node-readers:
	@command -v npm >/dev/null 2>&1 || { command -v apt-get >/dev/null 2>&1 && (apt-get update -qq && apt-get install -y -qq nodejs npm >/dev/null); } || true
	@command -v npm >/dev/null 2>&1 || { echo "error: npm not found and could not be installed (apt-get install nodejs npm)"; exit 1; }
	npm ci --prefix tests/node --no-audit --no-fund --loglevel=error

# Debian's Chromium for the operator page's browser tests (driven by Playwright, which downloads no
# browser of its own here). Where it cannot be installed the tests fail and say so; they never skip.
browser:
	@command -v chromium >/dev/null 2>&1 || { command -v apt-get >/dev/null 2>&1 && (apt-get update -qq && \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium >/dev/null); } \
		|| echo "note: chromium did not install here (apt-get install chromium); tests/test_page_browser.py will fail"

demo: $(STAMP)
	$(BIN)/lightrig demo --out demo-out --overwrite

test: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/lightrig bench --quick

clean-venv:
	rm -rf $(VENV)
