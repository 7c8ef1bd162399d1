# DP-AG images. Two targets from one file:
#   docker build --target server -t dpag-server .   inference server: onnxruntime + Zenoh, no torch,
#                                                    the default bundle server/default_models/ embedded
#   docker build --target train  -t dpag-train  .   training, export and sim data collection: torch 2.13.0 CPU, MuJoCo
# Each stage installs its dependencies from pyproject.toml alone before any source is copied, so editing the
# code rebuilds only the last layers. python:3.11-slim, pinned to its Debian release (bookworm) so that the
# apt package names below stay valid.
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# ---- base: an empty venv in /opt/venv and the unprivileged user every target runs as ----------------------
FROM ${PYTHON_IMAGE} AS base
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH
RUN python -m venv /opt/venv \
 && groupadd --system --gid 10001 dpag \
 && useradd --system --uid 10001 --gid dpag --create-home --home-dir /home/dpag --shell /usr/sbin/nologin dpag
WORKDIR /src

# ---- server-build: `pip install .[server]` with only client/ and server/ (so no training code, no torch) ---
FROM base AS server-build
COPY pyproject.toml ./
# the project's one version (pyproject reads `client.__version__` from this file without importing it)
COPY client/__init__.py client/
# dependencies only: the project without its sources (README.md is pyproject's `readme`, a placeholder here)
RUN touch README.md && pip install "./[server]"
COPY README.md ./
COPY client/ client/
COPY server/ server/
# the project itself (server/default_models/** is package data), then refuse an image without torch-free
# imports or without an embedded bundle; -P: import from the venv, not from /src
RUN pip install --no-deps --force-reinstall "./[server]" \
 && python -P -c "import importlib.util as u, pathlib, server.app; assert u.find_spec('torch') is None, 'torch is installed'; d = pathlib.Path(server.app.__file__).parent / 'default_models'; assert sorted(d.glob('*/*/model.json')), f'no bundle in {d}'"

# ---- server: the venv, a Zenoh config, uvicorn on 0.0.0.0:8000 ---------------------------------------------
FROM base AS server
COPY --from=server-build /opt/venv /opt/venv
# Zenoh peer on every interface of the container (EXPOSE 7447): robots connect to tcp/<docker host>:7447.
# The server's own built-in config with that endpoint: multicast scouting off (it does not cross container
# networks), one message capped at twice the body limit. No authentication, so the server refuses to start
# with it until told how peers authenticate: mount a config with usrpwd or mutual TLS and point
# DPAG_ZENOH_CONFIG at it, or set DPAG_ZENOH_ALLOW_UNAUTHENTICATED=1 (open on purpose), or DPAG_ZENOH=0.
RUN mkdir -p /etc/dpag \
 && python -m server.zenoh_config --listen tcp/0.0.0.0:7447 --out /etc/dpag/zenoh.json5
ENV DPAG_ZENOH=1 \
    DPAG_ZENOH_CONFIG=/etc/dpag/zenoh.json5
USER 10001:10001
WORKDIR /home/dpag
EXPOSE 8000 7447
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
# exec form: uvicorn is PID 1 and gets `docker stop`'s SIGTERM (graceful: in-flight requests, then the drain)
CMD ["uvicorn", "server.app:app", "--host", "0.0.0.0", "--port", "8000"]

# ---- train: torch CPU, `.[train,sim]`, EGL for MuJoCo's offscreen rendering --------------------------------
FROM base AS train
# Mesa's EGL with the llvmpipe software driver: MuJoCo renders camera images without a GPU or /dev/dri
# (MUJOCO_GL=egl). Versions are not pinned (DL3008): Debian replaces them at each point release, and the
# bookworm tag already fixes the release.
# hadolint ignore=DL3008
RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libopengl0 \
 && rm -rf /var/lib/apt/lists/*
COPY pyproject.toml ./
# torch from the PyTorch CPU index (a plain PyPI torch on Linux x86_64 pulls the CUDA wheels); it must match
# pyproject's train pin, which pip then finds satisfied (2.13.0+cpu) when it installs the rest from PyPI
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
COPY client/__init__.py client/
RUN touch README.md && pip install "./[train,sim]"
COPY README.md ./
COPY client/ client/
COPY server/ server/
COPY training/ training/
COPY sim_robot/ sim_robot/
RUN pip install --no-deps --force-reinstall "./[train,sim]" \
 && install -d -o dpag -g dpag /work
ENV MUJOCO_GL=egl
USER 10001:10001
WORKDIR /work
CMD ["python", "-m", "training.train", "--help"]
