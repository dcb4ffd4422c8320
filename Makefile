# occ — radar occupancy grids learned from lidar.  `make all` then `make test`.
comma   := ,
PY      := .venv/bin/python
OCC     := .venv/bin/occ
STAMP   := .venv/.installed
TIMED   := $(PY) scripts/timed.py
export NUMBA_CACHE_DIR ?= $(CURDIR)/.numba_cache

# The synthetic study `make all` runs (sized to finish in ~10 min on 2 CPU cores, 20 on a slow day).
# 30 scenes split 60/10/30 rather than the paper's 80/5/15: with so few scenes, 3 test scenes and
# 1 val scene make noisy numbers, and the train split keeps about as many frames as 80 % of 24.
# Lovasz+CE with a cosine schedule: in 8 CPU epochs Lovasz alone (the paper's, run to convergence)
# is still far from converged (K=1 test mIoU 0.407 vs 0.471 with +CE, measured on 24 scenes).
SCENES  ?= 30
SPLIT   ?= --val-fraction 0.1 --test-fraction 0.3
KS      ?= 1,5,10,20
EPOCHS  ?= 8
TRAIN   ?= --loss lovasz+ce --schedule cosine
SYNTH   := data/synth
STORE   := data/store.zarr
RESULTS := results
TIMES   := $(RESULTS)/timings.jsonl
REAL    := ../shared/nuscenes-real

.PHONY: setup test all bench clean real transfer presets seeds train train-keyframes train-presets eval report predict maps render export calibration results

setup: $(STAMP)

# Idempotent: the stamp is newer than pyproject.toml, so a second run installs nothing.
$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

# lint, then the suite on TEST_WORKERS processes (pytest-xdist; a test file stays on one worker, so its module
# fixtures are built once); prints how long it took (pytest's exit 5, nothing collected, fails too)
TEST_WORKERS ?= 2
test: setup
	@start=$$(date +%s); $(PY) -m ruff check . && $(PY) -m pytest tests -n $(TEST_WORKERS) --dist loadfile; rc=$$?; \
	  echo "make test: $$(( $$(date +%s) - start )) s, exit $$rc"; exit $$rc

$(SYNTH)/v1.0-synth/scene.json: | $(STAMP)
	@rm -f $(TIMES)
	$(TIMED) synth $(TIMES) -- $(OCC) synth --out $(SYNTH) --scenes $(SCENES) --seed 0 --workers 2

$(STORE)/zarr.json: $(SYNTH)/v1.0-synth/scene.json
	$(TIMED) build-dataset $(TIMES) -- $(OCC) build-dataset --dataroot $(SYNTH) --out $(STORE) --frames $(KS) $(SPLIT) --workers 2 --overwrite

# The nets train TRAIN_JOBS at a time, each on one torch thread in NHWC layout (TRAIN_LAYOUT): on 2 cores two
# such runs side by side train 2.15-2.88x the samples/s of one NCHW run on both threads (bench/train_layout.py, make
# all's store, the default preset). A net's numbers are reproducible for the same threads and layout, which fix its reductions' order.
# On more cores raise TRAIN_JOBS; TRAIN_LAYOUT= trains each net on every core.
TRAIN_JOBS   ?= 2
TRAIN_LAYOUT ?= --threads 1 --channels-last
# the side-by-side runs' output line by line (GNU make 4; make 3.81, macOS's, interleaves it)
OSYNC        := $(if $(filter 3.%,$(MAKE_VERSION)),,--output-sync=line)
NETS         := $(foreach k,$(subst $(comma), ,$(KS)),runs/k$(k)/best.pt)
# The stages run one after the other even under `make -j` (each uses both cores itself, and a parallel parent
# would build a net beside the sub-make that trains it); only the nets' sub-make runs jobs side by side.
SUBMAKE      := $(MAKE) --no-print-directory OCC_SUBMAKE=1 -j$(TRAIN_JOBS) $(OSYNC)
ifndef OCC_SUBMAKE
.NOTPARALLEL:
endif

# each net is calibrated right after training: temperature scaling on the val split (a few seconds),
# written into best.pt, config.json and runs/kK/calibration.json (occnet/learn/calibration.py)
runs/k%/best.pt: $(STORE)/zarr.json
	$(TIMED) train-k$* $(TIMES) -- $(OCC) train --store $(STORE) --frames $* --out runs/k$* --epochs $(EPOCHS) $(TRAIN) $(TRAIN_LAYOUT) --overwrite
	$(TIMED) calibrate-k$* $(TIMES) -- $(OCC) calibrate --checkpoint runs/k$*/best.pt

train: setup
	$(SUBMAKE) $(NETS)

# Table 1 and the frames curve in one call: ray trace and the nets at each K, both ISMs (their val grid search) at
# K = 20; the same result files `--baseline all --frames 20` and `--checkpoint runs/k20/best.pt` write, computed once
eval: train
	$(TIMED) eval $(TIMES) -- $(OCC) eval --store $(STORE) --frames $(KS) --overwrite

# The net as the sensor model of a mapper: predict the test scenes from radar alone, fuse global maps
# (net, both ISMs with the parameters eval chose, ray trace) scored against the lidar reference, one video.
# --stride 4 (a target every 4th sweep of each radar; with K=20 each sweep is still in 5 windows) keeps the
# three stages near 2 min of make all's 20 (measured per scene on a 2-core machine, README).
PRED    := data/pred.zarr
PREDICT ?= --stride 4
$(PRED)/zarr.json: runs/k20/best.pt
	$(TIMED) predict $(TIMES) -- $(OCC) predict --dataroot $(SYNTH) --checkpoint runs/k20/best.pt --store $(STORE) --split test --out $(PRED) $(PREDICT) --workers 2 --overwrite

predict: $(PRED)/zarr.json

# the val scenes too, for the visibility gate's operating point (chosen on them in `maps`, never on test)
PRED_VAL := data/pred-val.zarr
$(PRED_VAL)/zarr.json: runs/k20/best.pt
	$(TIMED) predict-val $(TIMES) -- $(OCC) predict --dataroot $(SYNTH) --checkpoint runs/k20/best.pt --store $(STORE) --split val --out $(PRED_VAL) $(PREDICT) --workers 2 --overwrite

# --fusion probabilistic (occnet/deploy/mapping.py) for every model with the net ungated (--visibility none), and the
# net's map once more with --fusion classes (each frame's argmax as a hit or miss) and once gated (occ map's default,
# --visibility gated: free evidence only up to the first return); ROS map_server maps (.pgm + .yaml) beside the PNGs. The gate's operating point (blocker, free
# threshold) is chosen first on the val scenes (--choose-gate: against the Gaussian ISM's val map, occnet/deploy/gate.py)
# into $(RESULTS)/maps-val/gate.json, which the gated test map reads.
maps: predict $(PRED_VAL)/zarr.json eval
	$(TIMED) map $(TIMES) -- $(OCC) map --pred $(PRED) --out $(RESULTS)/maps --workers 2 --models all --fusion probabilistic --visibility none --export ros --store $(STORE) --ism-params $(RESULTS) --overwrite
	$(TIMED) map-classes $(TIMES) -- $(OCC) map --pred $(PRED) --out $(RESULTS)/maps-classes --workers 2 --models all --fusion classes --store $(STORE) --ism-params $(RESULTS) --overwrite
	$(TIMED) choose-gate $(TIMES) -- $(OCC) map --pred $(PRED_VAL) --out $(RESULTS)/maps-val --workers 2 --models net,gaussian --choose-gate --store $(STORE) --ism-params $(RESULTS) --overwrite
	$(TIMED) map-gated $(TIMES) -- $(OCC) map --pred $(PRED) --out $(RESULTS)/maps-gated --workers 2 --models net,gaussian --fusion probabilistic --visibility gated --gate-params $(RESULTS)/maps-val --store $(STORE) --ism-params $(RESULTS) --overwrite

# ECE before / after the temperature of the net that maps, on the synthetic test split (reliability diagram)
calibration: runs/k20/best.pt
	$(TIMED) calibration-k20 $(TIMES) -- $(OCC) calibrate --checkpoint runs/k20/best.pt --store $(STORE) --split test --label "synthetic test" --out $(RESULTS)/calibration/k20_synthetic_test --overwrite

render: predict
	$(TIMED) render $(TIMES) -- $(OCC) render --pred $(PRED) --out $(RESULTS)/drive.mp4 --overwrite

# the deployable net: ONNX, checked against torch on the test split (prints the max abs difference)
export: runs/k20/best.pt
	$(TIMED) export $(TIMES) -- $(OCC) export --checkpoint runs/k20/best.pt --out runs/k20/model.onnx --store $(STORE) --overwrite

report: eval maps render export calibration
	$(OCC) report --out $(RESULTS) --store $(STORE) --runs runs --overwrite

all: setup report
	@echo "report: $(RESULTS)/REPORT.md"

# The real scene's regime: nuScenes keyframe extracts have radar and lidar at 2 Hz only, so the nets
# and the ISM parameters for `make real` come from a keyframes-only build of make all's synthetic
# dataroot (K counts keyframes: K = 3 is 1.5 s, the paper's span). Nothing of the real scene trains
# or tunes anything: every real frame (stride 1) is a test frame. The keyframe store takes every
# 2nd keyframe as a target and each net trains 8 epochs, as make all's nets do (4 nets x 8 x 1280
# samples, two nets at a time, about 10 min on an idle 2-core machine). The epochs are set by time:
# 2 left the nets noisy on the synthetic val split itself (the K=3 net's val mIoU fell from 0.443 after
# epoch 1 to 0.398 after epoch 2); 6 kept make real within its 20 min while each net trained alone, and at
# 6 the nets' synthetic val mIoU was still rising (best epoch 5 or 6 of 6 for every K). Never chosen on
# the real scene.
REAL_KS     ?= 1,3,5,10
REAL_EPOCHS ?= 8
# No training augmentation: make transfer finds input dropout best on the synthetic val split at K = 3,
# but at K = 1 a net trained with it can fail to learn the occupied class in 6 epochs (CHANGELOG.md),
# so none is applied across K. Opt in: REAL_AUG="--aug-dropout 0.26".
REAL_AUG    ?=
KF_STRIDE   ?= 2
KF_STORE    := data/synth-kf.zarr
KF_RUNS     := runs-kf
KF_RESULTS  := results-kf
KF_PRED_VAL := data/synth-kf-pred-val.zarr
REAL_STORE  := data/real.zarr
REAL_OUT    := results-real
REAL_TIMES  := $(REAL_OUT)/timings.jsonl

$(KF_STORE)/zarr.json: $(SYNTH)/v1.0-synth/scene.json
	@rm -f $(REAL_TIMES)
	$(TIMED) build-synth-keyframes $(REAL_TIMES) -- $(OCC) build-dataset --dataroot $(SYNTH) --out $(KF_STORE) --sweeps keyframes --frames $(REAL_KS) --stride $(KF_STRIDE) $(SPLIT) --workers 2 --overwrite

$(KF_RUNS)/k%/best.pt: $(KF_STORE)/zarr.json
	$(TIMED) train-keyframes-k$* $(REAL_TIMES) -- $(OCC) train --store $(KF_STORE) --frames $* --out $(KF_RUNS)/k$* --epochs $(REAL_EPOCHS) $(TRAIN) $(REAL_AUG) $(TRAIN_LAYOUT) --overwrite
	$(TIMED) calibrate-keyframes-k$* $(REAL_TIMES) -- $(OCC) calibrate --checkpoint $(KF_RUNS)/k$*/best.pt

KF_NETS := $(foreach k,$(subst $(comma), ,$(REAL_KS)),$(KF_RUNS)/k$(k)/best.pt)
train-keyframes: setup
	$(SUBMAKE) $(KF_NETS)

# The net that maps the real scene: the keyframe-regime net whose window spans what make all's mapping net
# (K = 20 sweeps, 1.5 s) spans: K = 3 keyframes = 1.5 s, the paper's span, fixed before any real frame is
# read. `occ predict` refuses a net whose training windows are over 2x longer or shorter than the input's.
REAL_MAP_K ?= 3
REAL_PRED  := data/real-pred.zarr

# How a keyframe net maps the real scene, make real's net and make seeds' alike (one shell line, each stage
# timed): its synthetic keyframe val predictions and the gate's choice on them (--choose-gate), then its
# real-scene predictions, their map ungated and their map gated at that choice. $(1) the checkpoint, $(2) the
# val prediction store, $(3) the gate's folder, $(4) the real prediction store, $(5) the maps' folder (gated:
# $(5)-gated), $(6) the timings file, $(7) a suffix of the stages' names, $(8) more flags of the ungated map.
real_map_chain = \
  $(TIMED) predict-synth-keyframes-val$(7) $(6) -- $(OCC) predict --dataroot $(SYNTH) --checkpoint $(1) --store $(KF_STORE) --split val --out $(2) --workers 2 --overwrite && \
  $(TIMED) choose-gate-keyframes$(7) $(6) -- $(OCC) map --pred $(2) --out $(3) --workers 2 --models net,gaussian --choose-gate --store $(KF_STORE) --ism-params $(KF_RESULTS) --overwrite && \
  v=$$($(OCC) dataroot-version --dataroot $(REAL)) && \
  $(TIMED) predict-real$(7) $(6) -- $(OCC) predict --dataroot $(REAL) --version $$v --checkpoint $(1) --out $(4) --overwrite && \
  $(TIMED) map-real$(7) $(6) -- $(OCC) map --pred $(4) --out $(5) --workers 2 --models all --fusion probabilistic --visibility none $(8) --store $(REAL_STORE) --ism-params $(KF_RESULTS) --overwrite && \
  $(TIMED) map-real-gated$(7) $(6) -- $(OCC) map --pred $(4) --out $(5)-gated --workers 2 --models all --fusion probabilistic --visibility gated --gate-params $(3) --store $(REAL_STORE) --ism-params $(KF_RESULTS) --overwrite

real: setup train-keyframes
	v=$$($(OCC) dataroot-version --dataroot $(REAL)) && $(TIMED) build-real $(REAL_TIMES) -- $(OCC) build-dataset --dataroot $(REAL) --version $$v --out $(REAL_STORE) --sweeps keyframes --frames $(REAL_KS) --stride 1 --split-by test --overwrite
	@set -e; for k in $(subst $(comma), ,$(REAL_KS)); do \
	  $(TIMED) eval-synth-keyframes-k$$k $(REAL_TIMES) -- $(OCC) eval --store $(KF_STORE) --models all --frames $$k --checkpoint $(KF_RUNS)/k$$k/best.pt --out $(KF_RESULTS) --overwrite; \
	  $(TIMED) eval-real-k$$k $(REAL_TIMES) -- $(OCC) eval --store $(REAL_STORE) --models all --frames $$k --ism-params $(KF_RESULTS) --checkpoint $(KF_RUNS)/k$$k/best.pt --out $(REAL_OUT) --overwrite; \
	done
	$(call real_map_chain,$(KF_RUNS)/k$(REAL_MAP_K)/best.pt,$(KF_PRED_VAL),$(KF_RESULTS)/maps-val,$(REAL_PRED),$(REAL_OUT)/maps,$(REAL_TIMES),,--export ros)
	$(TIMED) map-real-classes $(REAL_TIMES) -- $(OCC) map --pred $(REAL_PRED) --out $(REAL_OUT)/maps-classes --workers 2 --models all --fusion classes --store $(REAL_STORE) --ism-params $(KF_RESULTS) --overwrite
	$(OCC) render --pred $(REAL_PRED) --out $(REAL_OUT)/drive.mp4 --overwrite
	$(OCC) calibrate --checkpoint $(KF_RUNS)/k$(REAL_MAP_K)/best.pt --store $(KF_STORE) --split test --label "synthetic keyframe test" --out $(REAL_OUT)/calibration/k$(REAL_MAP_K)_synthetic_test --overwrite
	$(OCC) calibrate --checkpoint $(KF_RUNS)/k$(REAL_MAP_K)/best.pt --store $(REAL_STORE) --split test --label "real scene (information only)" --out $(REAL_OUT)/calibration/k$(REAL_MAP_K)_real --overwrite
	v=$$($(OCC) dataroot-version --dataroot $(REAL)) && $(OCC) show-labels --dataroot $(REAL) --version $$v --out $(REAL_OUT)/labels.png --overwrite
	$(OCC) report-real --out $(REAL_OUT) --store $(REAL_STORE) --frames $(REAL_KS) --synth-results $(KF_RESULTS) --overwrite
	@echo "report: $(REAL_OUT)/REPORT.md"

# The transfer ablation (after make real: it needs the real store and the ISMs' real results):
# one net per training augmentation (none; cluster dropout, clutter, pose jitter alone; those chosen
# together) on the synthetic keyframe store, as make real trains. An augmentation is chosen when it
# raises the synthetic val mIoU; each net's real-scene mIoU is reported, never used to choose.
# Not part of make all or make real (5 nets of REAL_EPOCHS epochs; about 12 min on 2 cores at the former 6 epochs).
TRANSFER_K ?= 3
transfer: setup $(KF_STORE)/zarr.json
	$(PY) -m bench.transfer --synth $(KF_STORE) --real $(REAL_STORE) --frames $(TRANSFER_K) --epochs $(REAL_EPOCHS) --ism-results $(REAL_OUT) --out $(REAL_OUT)/transfer

# The presets side by side (after make all and make real: it needs their stores and calibrated nets):
# 'small' (the plain U-Net at depth 4, 8x the default's FLOPs) trained as make all and make real train the default,
# and 'fast' distilled from it (--teacher), at K = 20 on $(STORE) and at K = $(REAL_MAP_K) keyframes on
# $(KF_STORE); then bench/presets.py (FLOPs, one-core frames/s float32 and int8, synthetic test and real
# per-frame mIoU) beside make all's and make real's default nets, and bench/int8.py (onnxruntime's int8
# variants of the default nets), into results/presets/. Not part of make all or make real.
PRESET_RUNS := runs-presets
$(PRESET_RUNS)/small-k20/best.pt: runs/k20/best.pt
	$(OCC) train --store $(STORE) --frames 20 --out $(@D) --preset small --epochs $(EPOCHS) $(TRAIN) $(TRAIN_LAYOUT) --overwrite
	$(OCC) calibrate --checkpoint $@
$(PRESET_RUNS)/fast-kd-k20/best.pt: $(PRESET_RUNS)/small-k20/best.pt
	$(OCC) train --store $(STORE) --frames 20 --out $(@D) --preset fast --teacher $< --epochs $(EPOCHS) $(TRAIN) $(TRAIN_LAYOUT) --overwrite
	$(OCC) calibrate --checkpoint $@
$(PRESET_RUNS)/small-kf/best.pt: $(KF_RUNS)/k$(REAL_MAP_K)/best.pt
	$(OCC) train --store $(KF_STORE) --frames $(REAL_MAP_K) --out $(@D) --preset small --epochs $(REAL_EPOCHS) $(TRAIN) $(REAL_AUG) $(TRAIN_LAYOUT) --overwrite
	$(OCC) calibrate --checkpoint $@
$(PRESET_RUNS)/fast-kd-kf/best.pt: $(PRESET_RUNS)/small-kf/best.pt
	$(OCC) train --store $(KF_STORE) --frames $(REAL_MAP_K) --out $(@D) --preset fast --teacher $< --epochs $(REAL_EPOCHS) $(TRAIN) $(REAL_AUG) $(TRAIN_LAYOUT) --overwrite
	$(OCC) calibrate --checkpoint $@

train-presets: setup
	$(SUBMAKE) $(PRESET_RUNS)/small-k20/best.pt $(PRESET_RUNS)/small-kf/best.pt
	$(SUBMAKE) $(PRESET_RUNS)/fast-kd-k20/best.pt $(PRESET_RUNS)/fast-kd-kf/best.pt

presets: train-presets
	@mkdir -p $(RESULTS)/presets
	taskset -c 0 $(PY) -m bench.presets --store $(STORE) --real $(REAL_STORE) \
	  --checkpoint fast=runs/k20/best.pt --checkpoint small=$(PRESET_RUNS)/small-k20/best.pt --checkpoint fast-kd=$(PRESET_RUNS)/fast-kd-k20/best.pt \
	  --real-checkpoint fast=$(KF_RUNS)/k$(REAL_MAP_K)/best.pt --real-checkpoint small=$(PRESET_RUNS)/small-kf/best.pt \
	  --real-checkpoint fast-kd=$(PRESET_RUNS)/fast-kd-kf/best.pt > $(RESULTS)/presets/.presets.tmp
	cat $(RESULTS)/presets/.presets.tmp && mv $(RESULTS)/presets/.presets.tmp $(RESULTS)/presets/presets.txt
	taskset -c 0 $(PY) -m bench.int8 --store $(STORE) --checkpoint runs/k20/best.pt --real $(REAL_STORE) \
	  --real-checkpoint $(KF_RUNS)/k$(REAL_MAP_K)/best.pt --real-store $(KF_STORE) > $(RESULTS)/presets/.int8.tmp
	cat $(RESULTS)/presets/.int8.tmp && mv $(RESULTS)/presets/.int8.tmp $(RESULTS)/presets/int8.txt

# Seeds of make real's keyframe nets (after make real: it needs its stores, ISM parameters and seed-0 nets):
# SEEDS x SEED_KS nets trained as make real trains seed 0, each scored per frame on scene-0916 and on the
# synthetic keyframe test split; the K = $(REAL_MAP_K) ones through make real's map chain (val predictions,
# --choose-gate, scene-0916's map gated at that choice and ungated); then bench/gate_variants.py for seed 0 and
# each seed: every gate candidate at its own val point, on the synthetic keyframe test split and on scene-0916
# (docs/visibility-gate.md). Information only: nothing here chooses anything. Not part of make real (13 min 23 s
# on the idle 2-core machine).
SEEDS     ?= 1 2
SEED_KS   ?= 1 3
SEED_RUNS := runs-seeds
SEED_OUT  := results-seeds
define seed_net
$(SEED_RUNS)/kf-k$(1)-s$(2)/best.pt: $(KF_STORE)/zarr.json
	$(OCC) train --store $(KF_STORE) --frames $(1) --out $$(@D) --epochs $(REAL_EPOCHS) $(TRAIN) $(REAL_AUG) $(TRAIN_LAYOUT) --seed $(2) --overwrite
	$(OCC) calibrate --checkpoint $$@
endef
$(foreach k,$(SEED_KS),$(foreach s,$(SEEDS),$(eval $(call seed_net,$(k),$(s)))))

seeds: setup
	$(SUBMAKE) $(foreach k,$(SEED_KS),$(foreach s,$(SEEDS),$(SEED_RUNS)/kf-k$(k)-s$(s)/best.pt))
	@set -e; for s in $(SEEDS); do for k in $(SEED_KS); do c=$(SEED_RUNS)/kf-k$$k-s$$s/best.pt; \
	  $(OCC) eval --store $(REAL_STORE) --models net --frames $$k --checkpoint $$c --out $(SEED_OUT)/real-k$$k-s$$s --overwrite; \
	  $(OCC) eval --store $(KF_STORE) --models net --frames $$k --checkpoint $$c --out $(SEED_OUT)/synth-k$$k-s$$s --overwrite; done; done
	@rm -f $(SEED_OUT)/timings.jsonl
	$(foreach s,$(SEEDS),$(call real_map_chain,$(SEED_RUNS)/kf-k$(REAL_MAP_K)-s$(s)/best.pt,data/seeds-pv-s$(s).zarr,$(SEED_OUT)/maps-k$(REAL_MAP_K)-s$(s)/maps-val,data/seeds-rp-s$(s).zarr,$(SEED_OUT)/maps-k$(REAL_MAP_K)-s$(s)/maps,$(SEED_OUT)/timings.jsonl,-s$(s)) &&) true
	@mkdir -p $(SEED_OUT); set -e; for s in 0 $(SEEDS); do \
	  if [ $$s = 0 ]; then c=$(KF_RUNS)/k$(REAL_MAP_K)/best.pt; pv=$(KF_PRED_VAL); rp=$(REAL_PRED); \
	  else c=$(SEED_RUNS)/kf-k$(REAL_MAP_K)-s$$s/best.pt; pv=data/seeds-pv-s$$s.zarr; rp=data/seeds-rp-s$$s.zarr; fi; \
	  $(OCC) predict --dataroot $(SYNTH) --checkpoint $$c --store $(KF_STORE) --split test --out data/seeds-pt-s$$s.zarr --workers 2 --overwrite; \
	  $(PY) -m bench.gate_variants --val-pred $$pv --val-store $(KF_STORE) --pred data/seeds-pt-s$$s.zarr --store $(KF_STORE) --ism-params $(KF_RESULTS) --out $(SEED_OUT)/gate-test-s$$s.json > $(SEED_OUT)/.gate-test-s$$s.tmp; \
	  mv $(SEED_OUT)/.gate-test-s$$s.tmp $(SEED_OUT)/gate-test-s$$s.txt; \
	  $(PY) -m bench.gate_variants --val-pred $$pv --val-store $(KF_STORE) --pred $$rp --store $(REAL_STORE) --ism-params $(KF_RESULTS) --out $(SEED_OUT)/gate-real-s$$s.json > $(SEED_OUT)/.gate-real-s$$s.tmp; \
	  mv $(SEED_OUT)/.gate-real-s$$s.tmp $(SEED_OUT)/gate-real-s$$s.txt; \
	done
	@echo "seeds: $(SEED_OUT)/"

# bench/transfer.py is `make transfer` (it needs make real's stores and trains 5 nets);
# bench/int8.py runs in `make presets` (it needs a trained net); bench/gate_variants.py runs in `make seeds`
# and by hand after make all / make real (it scores every gate candidate on their outputs: docs/visibility-gate.md)
# benches run as modules (python -m bench.NAME): those that write a fake store use labelgen/fake_store.py;
# each bench's output is also kept in results/bench/NAME.txt, for make results
bench: setup
	@mkdir -p $(RESULTS)/bench; for f in $(filter-out bench/transfer.py bench/int8.py bench/gate_variants.py,$(wildcard bench/*.py)); do n=$$(basename $$f .py); echo "== $$f"; \
	  $(PY) -m bench.$$n > $(RESULTS)/bench/.$$n.tmp || exit 1; cat $(RESULTS)/bench/.$$n.tmp; \
	  mv $(RESULTS)/bench/.$$n.tmp $(RESULTS)/bench/$$n.txt; done

# RESULTS.md from what make all, make real, make transfer and make bench wrote (never typed by hand)
results: setup
	$(PY) scripts/results.py RESULTS.md

clean:
	rm -rf data/synth data/*.zarr model.onnx data/*.partial runs runs-kf runs-presets results results-kf results-real .numba_cache .pytest_cache

