# Two set-up commands work on a fresh machine: `make demo` and `make test`.
# Both create the virtual environment when it is missing.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test bench venv clean policy

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch first: a CPU build of exactly this version lies on the machine's disk.
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/adaptor demo

test: $(STAMP)
	$(PY) -m pytest -q

# The shipped Transfer Cube policy, from nothing: 50 scripted episodes (seeds 0-49, ~70 s),
# 24,000 training steps (~50 min on 2 CPU cores), then 5,000 fine-tuning steps (~15 min) with
# half the samples' states at rest on the last command (the service's hand-over pauses), then
# the 50-episode evaluation.
policy: $(STAMP)
	$(VENV)/bin/adaptor collect --task transfer_cube --episodes 50 --seed 0 --out var/data/transfer_cube
	$(VENV)/bin/adaptor train --data var/data/transfer_cube --out var/runs/transfer_cube_base \
		--steps 24000 --batch-size 32 --lr 3e-4 --seed 0 --save-dtype float16
	$(VENV)/bin/adaptor train --data var/data/transfer_cube --out policies/checkpoints/transfer_cube \
		--init-from var/runs/transfer_cube_base --steps 5000 --batch-size 32 --lr 1e-4 --seed 1 \
		--settle-prob 0.5 --save-dtype float16
	$(VENV)/bin/adaptor eval --task transfer_cube --episodes 50

bench: $(STAMP)
	$(PY) bench/ik.py
	$(PY) bench/loop.py
	$(PY) bench/bus.py
	$(PY) bench/safety.py
	$(PY) bench/keyframes.py
	$(PY) bench/policy.py
	$(PY) bench/latency.py
	$(PY) bench/assist.py
	$(PY) bench/assist_ablation.py

clean:
	rm -rf $(VENV) bench/.venv-* bench/results
