# viik: every routine action. `make test` and `make serve` work on a fresh clone.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
SYSTEM_STAMP := $(VENV)/.system-packages
# Debian's Mesa gives EGL on the CPU (llvmpipe) for MuJoCo's offscreen rendering; Chromium and its
# driver run the inspector page's browser test; HAProxy the replicas test; bubblewrap the
# read-only root filesystem test.
APT_PACKAGES := libegl1 libegl-mesa0 libgl1 libglx-mesa0 libgles2 libosmesa6 chromium chromium-driver haproxy bubblewrap

.PHONY: install system-packages serve test lint bench bench-trac-ik train data export evaluate docs openapi clean \
	field-data field-train condition calibrate wheel load soak demo promote image-check

# The recipe below writes into runs/; the shipped model (models/viik-panda-default) changes
# only by `make promote`. NEW_MODEL is where `make export` puts the new one.
SHIPPED  := models/viik-panda-default
NEW_MODEL ?= runs/model
# The flow `make condition` starts from: the shipped base flow, or after `make train`, yours:
#   make condition BASE_FLOW=runs/default/checkpoint.pt
BASE_FLOW ?= $(SHIPPED)/base-flow-checkpoint.pt
# The scene field `make export` puts in the encoder and `make promote` ships: make field-train's.
FIELD ?= runs/field-rigs/field-checkpoint.pt
# The conditioned flow `make export` puts in the sampler and `make promote` ships: make condition's.
FLOW ?= runs/conditioned/checkpoint.pt

$(SYSTEM_STAMP):
	@if ! ldconfig -p | grep -q 'libEGL_mesa' || ! command -v chromedriver >/dev/null || \
	    ! command -v haproxy >/dev/null || ! command -v bwrap >/dev/null; then \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $(APT_PACKAGES); \
	  else echo "need root to install $(APT_PACKAGES) (or install them yourself)"; exit 1; fi; fi
	@mkdir -p $(VENV) && touch $@

$(STAMP): pyproject.toml client/pyproject.toml | $(SYSTEM_STAMP)
	@command -v $(PYTHON) >/dev/null || { echo "$(PYTHON) not found"; exit 1; }
	[ -x $(BIN)/python ] || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first and pinned: its CPU wheel; an unpinned torch would pull a CUDA build.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[serve,train,dev,bench,examples]' -e ./client
	touch $@

install: $(SYSTEM_STAMP) $(STAMP)

serve: install
	$(BIN)/viik serve --host 127.0.0.1 --port 8000

test: install
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

lint: install
	$(BIN)/ruff check .

bench: install
	$(BIN)/python -m bench.collision --json docs/bench/collision.json
	$(BIN)/python -m bench.service --json docs/bench/service.json
	$(BIN)/python -m bench.map_mode --json docs/benchmarks.json --figure docs/map-mode.png
	$(BIN)/python -m bench.map_mode --hard --json docs/benchmarks-hard.json --figure docs/map-mode-hard.png
	$(BIN)/python -m bench.map_mode_poses --json docs/bench/map_mode_poses.json
	$(BIN)/python -m bench.prior_free_rate --json docs/bench/prior_free_rate.json
	$(BIN)/python -m bench.adaptive_cells --json docs/bench/adaptive_cells.json
	$(BIN)/python -m bench.heuristics --json docs/bench/heuristics.json
	$(BIN)/python -m bench.idle_latency --json docs/bench/idle_latency.json
	$(BIN)/python -m bench.request_forms --json docs/bench/request_forms.json
	$(BIN)/python -m bench.image_only_margin --json docs/bench/image-only-margin.json
	$(BIN)/python -m bench.field_error --json docs/bench/field-error.json
	$(BIN)/python -m bench.image_pathway --json docs/bench/image-pathway.json

# Load on loopback: 1, 4, 16, 64 clients and an open-loop overload at twice capacity (about 1 minute).
load: install
	$(BIN)/python -m bench.load --json docs/bench/load.json

# Five minutes of distinct images, scenes and paths: the server's memory must stay flat.
soak: install
	$(BIN)/python -m bench.soak --minutes 5 --json docs/bench/soak.json

data: install
	$(BIN)/viik data generate --out data/default --configs 120000 --images 16 --shard-size 60000

# The shipped base flow's recipe (its checkpoint's train_config): batch 512, lr 5e-4, 45 000 steps, 120 min.
train: install
	$(BIN)/viik train --data data/default --out runs/default --minutes 120 --total-steps 45000 --batch 512 \
	  --lr 5e-4 --validate-every 1500

# The shipped scene field's recipe (docs/model.md): 1000 randomised workcells x 2 image sets, each from
# its own rig (a quarter the default rig, the rest random rigs of the envelope), the built-ins x 8; then
# the field, its image trunk from the single-rig field it replaced (base-field-checkpoint.pt).
field-data: install
	$(BIN)/viik field data --out data/field-rigs --scenes 1000 --builtin-image-sets 8 --image-sets 2 --labels 1000 \
	  --scenes-per-shard 10

field-train: install
	$(BIN)/viik field train --data data/field-rigs --out runs/field-rigs --minutes 78 --total-steps 8600 \
	  --validate-every 2000 --init-from $(SHIPPED)/base-field-checkpoint.pt --keep-snapshots

condition: install
	# 5000 steps on the scenes' uniform configurations, then resumed, tilted towards the free ones
	$(BIN)/viik field condition --flow-checkpoint $(BASE_FLOW) \
	  --field-checkpoint $(FIELD) --data data/field-rigs --out runs/conditioned \
	  --minutes 15 --total-steps 5000 --lr 1e-4
	$(BIN)/viik field condition --flow-checkpoint $(BASE_FLOW) \
	  --field-checkpoint $(FIELD) --data data/field-rigs --out runs/conditioned \
	  --minutes 19 --total-steps 33000 --lr 1e-4 --free-weight 4
	# the 19-minute budget ended that schedule early (the shipped run: step 23 139); anneal 4500 more steps
	step=$$($(BIN)/python -c "import torch; print(torch.load('runs/conditioned/checkpoint.pt', weights_only=False)['step'])"); \
	$(BIN)/viik field condition --flow-checkpoint $(BASE_FLOW) \
	  --field-checkpoint $(FIELD) --data data/field-rigs --out runs/conditioned \
	  --minutes 6 --total-steps $$((step + 4500)) --lr 1e-4 --free-weight 4

# A new model folder (NEW_MODEL), never the shipped one; then calibrate and evaluate it there.
export: install
	$(BIN)/viik export --checkpoint $(FLOW) --field-checkpoint $(FIELD) --out $(NEW_MODEL) \
	  --model-id viik-panda-default --temperature 0.6

# The margin: the smallest on the sweep whose predicted-free goals collide at most 0.5 % of the time on the
# calibration workcells (default and random rigs in turn), keeping at least half of the free (docs/rig.md).
calibrate: install
	$(BIN)/viik calibrate --model $(NEW_MODEL) --write-card --target-collision 0.005 --min-kept 0.5

# Evaluates NEW_MODEL into NEW_MODEL/evaluation; the README's tables: make evaluate MODEL=$(SHIPPED) EVAL_OUT=docs/evaluation
MODEL ?= $(NEW_MODEL)
EVAL_OUT ?= $(MODEL)/evaluation
evaluate: install
	$(BIN)/viik evaluate --model $(MODEL) --out $(EVAL_OUT) --write-card
	$(BIN)/viik evaluate-rigs --model $(MODEL) --out $(EVAL_OUT)
	$(BIN)/python -m bench.rig_curve --run runs/field-rigs --model $(MODEL) --json $(EVAL_OUT)/rig-curve.json

# The explicit step that replaces the shipped model: NEW_MODEL's card and ONNX files, and the
# checkpoints it came from (for resuming), into models/viik-panda-default.
promote:
	@test -f $(NEW_MODEL)/model.json || { echo "no model in $(NEW_MODEL): run make export (and calibrate, evaluate) first"; exit 1; }
	cp $(NEW_MODEL)/model.json $(NEW_MODEL)/encoder.onnx $(NEW_MODEL)/sampler.onnx $(SHIPPED)/
	[ "$(FLOW)" = "$(SHIPPED)/train-checkpoint.pt" ] || cp $(FLOW) $(SHIPPED)/train-checkpoint.pt
	[ "$(FIELD)" = "$(SHIPPED)/field-checkpoint.pt" ] || cp $(FIELD) $(SHIPPED)/field-checkpoint.pt
	[ "$(BASE_FLOW)" = "$(SHIPPED)/base-flow-checkpoint.pt" ] || cp $(BASE_FLOW) $(SHIPPED)/base-flow-checkpoint.pt
	@echo "models/viik-panda-default replaced; run make test and commit it"

# The service and the planner end to end: plans in env-5, writes scratch/demo/path-env-5.{json,png}.
demo: install
	$(BIN)/python -m examples.planner.demo --scene env-5 --out scratch/demo

# The Dockerfile's stages built and docker-compose.yml's flow run in chroots, for a machine with
# no Docker engine (root, debootstrap and the package registries; not part of make test).
image-check: install
	command -v debootstrap >/dev/null || apt-get install -y debootstrap
	$(BIN)/python .ci/image_check.py --planner

docs: install
	$(BIN)/python -m bench.scene_pictures
	$(BIN)/python -m bench.figures
	$(BIN)/python -m examples.planner.demo --scene env-5 --out scratch/demo && cp scratch/demo/path-env-5.png docs/planner-env-5.png

openapi: install
	$(BIN)/python -m viik.service.openapi

# The distribution: one import root (viik), the default model as package data, no checkpoints.
wheel: install
	$(BIN)/pip wheel -q --no-deps --no-build-isolation -w dist .
	@ls dist/viik-*.whl

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache build dist
