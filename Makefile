# Two commands matter: `make run` and `make test`. Both set up .venv first if needed.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.eamp-installed
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1
export EAMP_ZENOH__MULTICAST := false
# PyPI's Linux torch wheel bundles CUDA (GBs more); on a machine whose pip takes torch from
# PyPI, `make setup TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu` in a new .venv gets the
# CPU build (pip keeps a torch already installed)
TORCH_INDEX_URL ?=
# pytest-xdist workers: the suite waits on subprocesses and the bus more than it computes, so
# two workers on two cores take about half the time; 0 runs it in this one process
TEST_WORKERS ?= 2

.PHONY: setup solver run test test-quick lint format student clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q $(if $(TORCH_INDEX_URL),--extra-index-url $(TORCH_INDEX_URL)) -e '.[dev]'
	@$(PY) -c "import torch; torch.version.cuda and print('note: torch', torch.__version__, \
	'was installed with CUDA; for the CPU build: rm -rf $(VENV) && make setup TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu')"
	$(PY) -m services.controller --build-solver
	touch $(STAMP)

solver: setup  # (re)build the controller's compiled solver cache
	$(PY) -m services.controller --build-solver

run: setup
	$(VENV)/bin/eamp run --scenario logistics-hard --method eamp --seed 0 --out runs/demo
	@echo "wrote runs/demo/: metrics.json trace.jsonl bev.png speed.png logs/"

test: setup
	$(PY) -m pytest -q -n $(TEST_WORKERS)

test-quick: setup  # the same without the whole-stack episodes marked slow (CI runs `make test`)
	$(PY) -m pytest -q -n $(TEST_WORKERS) -m "not slow"

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: setup
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

# The README's ten commands that rebuild the shipped student's recipe from empty data/ folders
# (about 4.5 h on 2 cores), then Experiment 1; the last training overwrites
# services/strategy/checkpoints/. They build a close sibling of the shipped file, not its bytes
# (services/strategy/checkpoints/README.md says why).
EAMP := $(VENV)/bin/eamp
# numpy's and oneDNN's AVX-512 kernels round some floats differently: without them an AVX-512
# machine builds the same datasets and students as one without (docs/distillation.md,
# "Pinning the numerics")
student: export NPY_DISABLE_CPU_FEATURES := X86_V4 AVX512_ICL AVX512_SPR
student: export ONEDNN_MAX_CPU_ISA := AVX2
student: setup
	$(EAMP) dataset build --out data/distill --workers 2
	$(EAMP) train student --kind compact --data data/distill --seed 0 --members 5 --out data/distill/student-base.pt
	$(EAMP) dataset build --out data/onpolicy --keyframes onpolicy --student data/distill/student-base.pt \
	    --n-train 500 --n-heldout 0 --train-seed0 2300000 --workers 2
	$(EAMP) dataset outcomes --data data/onpolicy --split train --workers 2
	$(EAMP) dataset build --out data/distill-more --n-train 2000 --n-heldout 0 --train-seed0 3000000 --workers 2
	$(EAMP) dataset build --out data/distill-more2 --n-train 2000 --n-heldout 0 --train-seed0 4000000 --workers 2
	$(EAMP) dataset build --out data/distill-more3 --n-train 4000 --n-heldout 0 --train-seed0 5000000 --workers 2
	$(EAMP) dataset build --out data/distill-more4 --n-train 5000 --n-heldout 0 --train-seed0 6000000 --workers 2
	$(EAMP) dataset build --out data/distill-more5 --n-train 3000 --n-heldout 0 --train-seed0 7000000 --workers 2
	$(EAMP) train student --kind compact --data data/distill --extra-data data/distill-more \
	    --extra-data data/onpolicy --extra-data data/distill-more2 --extra-data data/distill-more3 \
	    --extra-data data/distill-more4 --extra-data data/distill-more5 \
	    --extra-label verified --extra-label near-best --extra-label verified \
	    --extra-label verified --extra-label verified --extra-label verified \
	    --seed 0 --members 5 --out services/strategy/checkpoints/compact_student.pt
	$(EAMP) bench exp1 --data data/distill

clean:
	rm -rf $(VENV) .pytest_cache runs
