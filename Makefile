# CAPE for Blender. `make demo` and `make test` are the whole set-up on a fresh machine:
# both create the virtualenv .venv from requirements.txt when it is missing or stale.
SHELL := /bin/bash
PY_SYS ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export ANNY_CACHE_DIR := $(CURDIR)/.cache/anny
export PYTHONPATH := $(CURDIR)
export PIP_DISABLE_PIP_VERSION_CHECK := 1

BODY := models/bodies/anny_default.npz
BUNDLE := models/cape-anny-default

.PHONY: venv test demo body bundle-untrained extension clean

$(STAMP): requirements.txt
	@test -x $(PY) || $(PY_SYS) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt
	@touch $@

venv: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q tests

# Regenerate the open default body from anny's bundled assets (offline, deterministic).
body: $(STAMP)
	$(PY) -m capenet.body.anny_body $(BODY)

# Placeholder bundle from an untrained network (until a trained model is shipped).
bundle-untrained: $(STAMP)
	$(PY) -m capenet.export --untrained --config configs/default.toml --body $(BODY) --out $(BUNDLE)

# The extension zip (Blender's extension CLI, default bundle and onnxruntime wheels inside).
extension: $(STAMP)
	$(PY) scripts/build_extension.py

# The demo: default body + built-in motion, baked in two outfits, Alembic, and a picture.
demo: $(STAMP)
	@mkdir -p out
	$(PY) scripts/bake_anim.py --demo --outfit shortlong --seed 3 --alembic out/demo.abc --save out/demo.blend
	$(PY) scripts/render_demo.py --blend out/demo.blend --out out/demo.png --outfits shortshort,longlong
	@echo "demo: out/demo.abc, out/demo.blend, out/demo.png"

clean:
	rm -rf out dist build .pytest_cache
