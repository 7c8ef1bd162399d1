# Two commands for a fresh machine (README): `make demo` runs the product, `make test` runs the suite.
# Both create .venv/ and install what they need on first use.
PY := .venv/bin/python
STAMP := .venv/.installed-all

.PHONY: demo test test-fast lint client-check venv bench clean

$(STAMP): pyproject.toml
	python3 -m venv .venv
	.venv/bin/pip install --quiet --upgrade pip
	.venv/bin/pip install --quiet -e '.[all]'
	touch $(STAMP)

venv: $(STAMP)

# LeRobot's own loader, in a venv of its own, for a slow test (devkit/lerobot_venv.py)
LEROBOT_STATUS := .venv-lerobot/install-status
$(LEROBOT_STATUS): | $(STAMP)
	$(PY) -m devkit.lerobot_venv

demo: $(STAMP)
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(PY) -m sim_robot.demo

# one pytest worker per core (at most 4); a file's tests stay on one worker, so its fixtures are built once there
PYTEST_WORKERS := -n auto --maxprocesses=4 --dist loadfile

test: $(STAMP) $(LEROBOT_STATUS)
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(PY) -m pytest -q $(PYTEST_WORKERS)

test-fast: $(STAMP)
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(PY) -m pytest -q $(PYTEST_WORKERS) -m "not slow"

lint: $(STAMP)
	.venv/bin/ruff check .
	.venv/bin/ruff format --check .
	.venv/bin/mypy

# the robot-side client alone (client/pyproject.toml): vermin for Python 3.8, its tests in fresh 3.8 and 3.13 venvs
client-check: $(STAMP)
	bash .ci/client_check

bench: $(STAMP)
	$(PY) -m bench.train_step
	$(PY) -m bench.sim_speed
	$(PY) -m bench.serve_latency
	$(PY) -m bench.robot_loop
	$(PY) -m bench.inference

clean:
	rm -rf .venv .venv-lerobot .pytest_cache
