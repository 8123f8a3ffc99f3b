# MOB: `make mob` builds a store end to end, `make test` runs the suite.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STORE ?= mob.zarr
DEMO_DIR ?= demo_corpus
DEMO_N ?= 24
WORKERS ?= 2

.PHONY: install install-browser system-deps mob test bench clean zoo-demo

$(BIN)/.installed: pyproject.toml constraints-cpu.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints-cpu.txt -e '.[dev,train,video]'
	touch $@

install: $(BIN)/.installed

# Debian's Chromium for the viewer's browser test (tests/test_serve_browser.py); needs root.
install-browser:
	command -v chromium >/dev/null || (apt-get update -qq && apt-get install -y -qq chromium >/dev/null)

# Debian libraries for headless rendering (hoi-generate --video): Mesa's EGL and its software
# rasterizer, so pyrender draws without a display or a GPU. Needs root (CI runs it in .ci/run).
SYSTEM_PACKAGES := libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 libglu1-mesa
system-deps:
	dpkg -s $(SYSTEM_PACKAGES) >/dev/null 2>&1 || (apt-get update -q && apt-get install -y -q --no-install-recommends $(SYSTEM_PACKAGES))

# With MOB_DATA_ROOT set, build every corpus found there per manifests/mob.yaml;
# otherwise generate the embedded demo corpus (AMASS format) and build that.
mob: install
ifdef MOB_DATA_ROOT
	$(BIN)/mob-builder build manifests/mob.yaml --data-root "$(MOB_DATA_ROOT)" --out $(STORE) --workers $(WORKERS)
else
	$(BIN)/mob-builder demo-corpus $(DEMO_DIR) --n $(DEMO_N) --seed 0
	$(BIN)/mob-builder ingest $(DEMO_DIR) --corpus amass --out $(STORE) --workers $(WORKERS)
endif
	$(BIN)/mob-builder windows $(STORE) --workers $(WORKERS)
	$(BIN)/mob-builder validate $(STORE)
	$(BIN)/mob-builder info $(STORE)

# demo-tiny, the zoo's shipped entry: the tiny config trained on the demo store on CPU, evaluated on
# its test split, registered (hoi_controller/zoo/registry.json + weights/demo-tiny.safetensors).
# Beside it its "w/o occupancy" ablation, demo-tiny-no-occupancy: the same config, iterations and
# batch with model.use_occupancy=false, evaluated on its own (its registry figures) and as a row of
# demo-tiny's table, registered as demo-tiny's ablation (hoi-eval --checkpoint demo-tiny adds its row).
ZOO_STORE ?= demo.zarr
ZOO_RUN ?= runs/demo-tiny
ZOO_ABLATION_RUN ?= $(ZOO_RUN)-no-occupancy
ZOO_ITERATIONS ?= 100
ZOO_BATCH ?= 16
ZOO_STEP = step-$(shell printf %07d $(ZOO_ITERATIONS)).pt
ZOO_CHECKPOINT = $(ZOO_RUN)/checkpoints/$(ZOO_STEP)
ZOO_ABLATION_CHECKPOINT = $(ZOO_ABLATION_RUN)/checkpoints/$(ZOO_STEP)
ZOO_TRAIN = $(BIN)/hoi-train --shards $(ZOO_STORE) --config tiny --set train.iterations=$(ZOO_ITERATIONS) \
	--set train.batch_size=$(ZOO_BATCH) --set train.log_every=10 --device cpu --no-tensorboard
zoo-demo: install
	$(BIN)/mob-builder demo-corpus $(DEMO_DIR) --n $(DEMO_N) --seed 0
	$(BIN)/mob-builder ingest $(DEMO_DIR) --corpus amass --out $(ZOO_STORE) --workers $(WORKERS)
	$(BIN)/mob-builder windows $(ZOO_STORE) --workers $(WORKERS)
	$(ZOO_TRAIN) --out $(ZOO_RUN)
	$(ZOO_TRAIN) --set model.use_occupancy=false --out $(ZOO_ABLATION_RUN)
	$(BIN)/hoi-eval --checkpoint $(ZOO_ABLATION_CHECKPOINT) --shards $(ZOO_STORE) --split test \
		--out $(ZOO_ABLATION_RUN)/eval --device cpu
	$(BIN)/hoi-eval --checkpoint $(ZOO_CHECKPOINT) --shards $(ZOO_STORE) --split test --out $(ZOO_RUN)/eval \
		--baseline "w/o occupancy=$(ZOO_ABLATION_CHECKPOINT)" --device cpu
	$(BIN)/hoi-zoo register $(ZOO_CHECKPOINT) --eval $(ZOO_RUN)/eval --name demo-tiny \
		--description "tiny config (d=64), $(ZOO_ITERATIONS) iterations of batch $(ZOO_BATCH) on the 24-motion demo store, CPU"
	$(BIN)/hoi-zoo register $(ZOO_ABLATION_CHECKPOINT) --eval $(ZOO_ABLATION_RUN)/eval --name demo-tiny-no-occupancy \
		--ablation-of demo-tiny --ablation "w/o occupancy" \
		--description "demo-tiny w/o occupancy: the same training with model.use_occupancy=false"
	$(BIN)/hoi-zoo verify demo-tiny
	$(BIN)/hoi-zoo verify demo-tiny-no-occupancy

test: install
	$(BIN)/python -m pytest -q

bench: install
	$(BIN)/python bench/voxelize.py
	$(BIN)/python bench/ingest.py
	$(BIN)/python bench/loader.py
	$(BIN)/python bench/train_step.py
	$(BIN)/python bench/chair_iou.py
	$(BIN)/python bench/serve.py
	$(BIN)/python bench/fanout.py
	$(BIN)/python bench/rollout.py
	$(BIN)/python bench/eval.py

clean:
	rm -rf $(STORE) $(DEMO_DIR) runs .pytest_cache
