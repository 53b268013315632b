# All set-up is done by these targets on a fresh machine.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
EXTRAS ?= models,nuscenes,waymo,ground,viz,dist,rerun,diffusion,dev
DEMO_DIR ?= demo_out

.PHONY: install demo test test-slow bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

# torch goes first: a CPU wheel lies on local disk; a plain resolve would pull a CUDA build.
$(STAMP): $(BIN)/python pyproject.toml
	@# open3d needs libusb at import time; bare Debian images lack it.
	@ldconfig -p 2>/dev/null | grep -q libusb-1.0 || (apt-get update -qq && apt-get install -y -qq libusb-1.0-0) \
		|| echo "warning: could not install libusb-1.0-0 (needed by open3d): run 'sudo apt-get install libusb-1.0-0'"
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e ".[$(EXTRAS)]"
	@touch $(STAMP)

install: $(STAMP)

# ogmkit makes the data (no torch needed); lopr_models evaluates a forecaster on it.
demo: install
	$(BIN)/python -m ogmkit.demo --out $(DEMO_DIR)
	$(BIN)/lopr eval --data $(DEMO_DIR)/data.zarr --split all --horizons 15,30 \
		--models "fixed_frame,ego_warp_cv,ego_warp_plan,ego_warp_cv::fill=fixed_frame" \
		--samples 1 --max-sequences 40 --gifs 2 --out $(DEMO_DIR)/results
	$(BIN)/ogmkit replay $(DEMO_DIR)/nuscenes --scene synth-0000 --model ego_warp_cv --max-sweeps 200 \
		--out $(DEMO_DIR)/live.mp4

test: install
	$(BIN)/python -m pytest -q

test-slow: install
	$(BIN)/python -m pytest -q -m slow

bench: install
	for b in benchmarks/*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) $(DEMO_DIR) .pytest_cache
