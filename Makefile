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
# training: DATA is a packed dataset folder (make simdata: Blender cloth, the default; make data:
# procedural garments, DATA=data/synthetic), or a CAPE release folder (then give SMPL_MODEL=your
# licensed SMPL .npz/.pkl, optionally FACES=...), converted first into data/cape
DATA ?= data/simulated
CONFIG ?= configs/default.toml
RUN ?= runs/default
HOURS ?= 0
THREADS ?= 0
SMPL_MODEL ?=
FACES ?=
# TB=DIR: make train also writes TensorBoard event files there (docs/farm.md)
TB ?=

.PHONY: venv test demo mocap-picture body bundle-untrained extension data simdata farm-simdata farm-bake train train-baseline dynfit eval eval-doc bundle bench bench-doc clean

$(STAMP): requirements.txt
	@test -x $(PY) || $(PY_SYS) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt
	@touch $@

venv: $(STAMP)

# The suite in parallel: one pytest-xdist worker per core, at most 4 (the slowest module takes about
# a third of the whole on 2 cores, so more workers gain little and each holds torch and bpy), each
# test module whole in one worker (its module fixtures are built once), the slowest modules first.
# TEST_JOBS=1 runs it in one worker.
TEST_JOBS ?= $(shell n=$$(nproc 2>/dev/null || echo 2); echo $$(( n < 4 ? n : 4 )))
test: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_JOBS) --dist loadfile --no-loadscope-reorder --durations=15 tests

# Regenerate the open default body from anny's bundled assets (offline, deterministic).
body: $(STAMP)
	$(PY) -m capenet.body.anny_body $(BODY)

# Placeholder bundle from an untrained network (until a trained model is shipped).
bundle-untrained: $(STAMP)
	$(PY) -m capenet.export --untrained --config configs/default.toml --body $(BODY) --out $(BUNDLE)

# The extension zips, one per platform (Blender's extension CLI, default bundle and onnxruntime wheels inside).
extension: $(STAMP)
	$(PY) scripts/build_extension.py

# The demo: default body + built-in motion, baked in two outfits, Alembic, and a picture.
demo: $(STAMP)
	@mkdir -p out
	$(PY) scripts/bake_anim.py --demo --outfit shortlong --seed 3 --materials --alembic out/demo.abc --save out/demo.blend
	$(PY) scripts/render_demo.py --blend out/demo.blend --out out/demo.png --outfits shortshort,longlong
	@echo "demo: out/demo.abc, out/demo.blend, out/demo.png"

# The default model on captured motion (3.2 s of CMU mocap, docs/motions/README.md): baked on the
# demo rig and rendered undressed and in two outfits, docs/images/mocap.png.
mocap-picture: $(STAMP)
	@mkdir -p out
	$(PY) scripts/bake_anim.py --demo --pose-file docs/motions/cmu_131_01_dance.npz --outfit longlong --seed 0 --materials --save out/mocap.blend
	$(PY) scripts/render_demo.py --blend out/mocap.blend --out docs/images/mocap.png --frames 1,14,27,40,53,66,77 --outfits shortshort,longlong --size 2600x1900

# Synthetic training data on the default body (deterministic by seed).
data: $(STAMP)
	$(PY) -m capenet.data.synthetic --out data/synthetic --seed 0

# Training data from Blender's cloth solver on the default body (resumable: a rerun simulates
# only what is missing; JOBS worker processes; ~125 min on 2 cores: the v3 data's 96 sequences in 44 min,
# its 16 speed replays 8 min and 16 test repeats 12 min, each 72 training sequences more about 30 min).
JOBS ?= 2
simdata: $(STAMP)
	$(PY) -m capenet.data.simulated --out data/simulated --jobs $(JOBS)

# The same through the Open Job Description template a farm runs (farm/simdata.yaml), locally.
CHUNKS ?= 8
farm-simdata: $(STAMP)
	$(VENV)/bin/openjd run farm/simdata.yaml -p ProjectDir=$(CURDIR) -p OutDir=$(CURDIR)/data/simulated \
	  -p Python=$(CURDIR)/$(PY) -p Chunks=$(CHUNKS) --step Pack --run-dependencies

# Bake a shot list (JSON or CSV, docs/farm.md) through farm/bake_shots.yaml, locally: one openjd
# session per shot (openjd run ends a session at its first failing task; a farm runs the others,
# and so does this); a rerun skips the shots whose outputs are up to date. FORCE=yes bakes all.
SHOTS ?=
FORCE ?= no
farm-bake: $(STAMP)
	@test -n "$(SHOTS)" || { echo "farm-bake: give the shot list, e.g. make farm-bake SHOTS=shots.json"; exit 2; }
	$(PY) scripts/farm_shot.py local $(SHOTS) -- $(VENV)/bin/openjd run farm/bake_shots.yaml -p ProjectDir=$(CURDIR) \
	  -p Python=$(CURDIR)/$(PY) -p Force=$(FORCE)

# Train CAPE with the config's schedule; resumes a stopped run. HOURS=3 stops cleanly after 3 h.
train: $(STAMP)
	$(PY) -m capenet.train --config $(CONFIG) --data $(DATA) --run $(RUN) --resume --max-hours $(HOURS) --threads $(THREADS) \
	  $(if $(SMPL_MODEL),--smpl-model $(SMPL_MODEL)) $(if $(FACES),--faces $(FACES)) $(if $(TB),--tensorboard $(TB))

# Stage two of a motion model: the dynamic head alone fitted to the frozen pose-only network's
# residuals (capenet.dynfit); writes $(RUN)/dynfit.pt and dynfit.json (make bundle does not use it).
# Without $(RUN)/best.pt it starts from the shipped network's kept weights ($(WEIGHTS)).
# DYNFIT_ARGS: its options (python -m capenet.dynfit -h); the default is the shipped v3.4's stage:
# v3.3's head refitted from itself with the fold loss at weight 2 (make train, make dynfit, then
# make bundle CKPT=runs/default/dynfit.pt make the shipped bundle; docs/evaluation.md History 14).
DYNFIT_ARGS ?= --reinit 0 --fold 2 --epochs 12 --patience 4
dynfit: $(STAMP)
	$(PY) -m capenet.dynfit --checkpoint $(if $(wildcard $(RUN)/best.pt),$(RUN)/best.pt,$(WEIGHTS)) --data $(DATA) \
	  --out $(RUN)/dynfit.pt --threads $(THREADS) $(DYNFIT_ARGS)

# The unconditioned CoMA-style autoencoder baseline of the evaluation: the default network and
# data, trained from scratch (configs/scratch.toml; the default config fine-tunes from v3's weights).
BASELINE_CONFIG ?= configs/scratch.toml
train-baseline: $(STAMP)
	$(PY) -m capenet.train --model coma --config $(BASELINE_CONFIG) --data $(DATA) --run runs/coma --resume --max-hours $(HOURS) --threads $(THREADS)

# Export the best checkpoint of RUN (or CKPT, e.g. CKPT=runs/default/dynfit.pt) as the default
# bundle, keeping its network weights in WEIGHTS (in git: checkpoints live in runs/, which a new
# machine does not have); without a checkpoint, re-export the bundle from those kept weights.
WEIGHTS := models/weights/cape-anny-default.npz
CKPT ?= $(RUN)/best.pt
bundle: $(STAMP)
	@if [ -f $(CKPT) ]; then \
	  $(PY) -m capenet.export --checkpoint $(CKPT) --body $(DATA)/body.npz --out $(BUNDLE) --save-weights $(WEIGHTS); \
	else \
	  echo "no $(CKPT): re-exporting $(BUNDLE) from $(WEIGHTS)"; \
	  $(PY) -m capenet.export --weights $(WEIGHTS) --body $(BODY) --out $(BUNDLE); \
	fi

# Evaluate the shipped bundle on the test split: eval/report.json (with the pictures of decoded
# meshes under docs/images/), then docs/evaluation.md from the report (capenet.evaluate_report).
eval: $(STAMP)
	$(PY) -m capenet.evaluate --bundle $(BUNDLE) --data $(DATA) --coma runs/coma/best.pt

# The results section of docs/evaluation.md and docs/images/posedep.png again from eval/report.json alone.
eval-doc: $(STAMP)
	$(PY) -m capenet.evaluate_report --report eval/report.json --doc docs/evaluation.md

# Speed of the default bundle: decoder, live preview, bake, against the cloth simulation.
bench: $(STAMP)
	$(PY) -m capenet.bench --bundle $(BUNDLE)

# docs/performance.md and its pictures again from bench/results.json, without measuring.
bench-doc: $(STAMP)
	$(PY) -m capenet.bench_report --results bench/results.json --doc docs/performance.md

clean:
	rm -rf out dist build .pytest_cache
