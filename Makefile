# Two commands do everything on a fresh machine: `make demo` and `make test`.
# Both create .venv on first use and are quick on a second run (the install is
# redone only when pyproject.toml changes).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# The CPU build of torch that lies on this machine's disk; a bare `torch` could pull CUDA.
TORCH  ?= torch==2.13.0
export PYOPENGL_PLATFORM ?= egl
# Spinning OpenMP threads are several times slower on a busy 2-core machine (docs/performance.md).
export OMP_WAIT_POLICY ?= PASSIVE

.PHONY: setup demo test bench model clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -e ".[ros,onnx,test]"
	@# editable installs skip data files: register kpn_ros in the ament index for `ros2 run`
	$(PY) -m kpn_ros.ament
	@touch $(STAMP)

demo: $(STAMP)
	$(PY) -m kpn_core.demo --out demo_out

# Two workers, a module each at a time, in tests/conftest.py's order (the longest first;
# xdist would otherwise reorder the modules by their number of tests).
test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder

bench: $(STAMP)
	$(PY) benchmarks/render.py
	$(PY) benchmarks/inference.py
	$(PY) benchmarks/train_throughput.py
	$(PY) benchmarks/sfm.py --threads 2
	$(PY) benchmarks/node_latency.py

# The shipped model, rebuilt from car32-black in about 6.3 hours on 2 cores; run it again to resume (docs/models.md).
RUNS ?= runs/default
model: $(STAMP)
	bash benchmarks/reproduce_default.sh $(RUNS)

clean:
	rm -rf $(VENV) demo_out .pytest_cache
