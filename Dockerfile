# syntax=docker/dockerfile:1
# edgetraj images (see docs/deploy.md).
#
#   docker build -t edgetraj .                        # `runtime`, the last stage: torch-free
#   docker build --target train -t edgetraj:train .   # adds torch and SUMO: simulate/train/export
#   docker run --rm -v "$PWD/export:/work/export:ro" -v "$PWD/rec:/work/rec:ro" \
#       -v "$PWD/out:/work/out" --user "$(id -u):$(id -g)" \
#       edgetraj predict --model export/model.int8.onnx --data rec --out out/pred --video
#
# The runtime stage holds the core dependencies only (numpy, onnxruntime,
# opencv-python-headless, onnx, click), installed from the wheel with the pins of
# constraints.txt: tests/test_deploy.py repeats these steps in a fresh virtual environment
# (no Docker engine in CI) and runs predict, bench and budget from there.

# An exact tag (Debian 12, CPython 3.11 as in development); pin by digest too where your
# registry policy wants it: FROM python:3.11.14-slim-bookworm@sha256:<digest>.
ARG PYTHON_IMAGE=python:3.11.14-slim-bookworm

# --- build: the wheel, and the core install in /opt/edgetraj ---------------------------------
FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore
WORKDIR /src
COPY pyproject.toml constraints.txt README.md ./
COPY edgetraj ./edgetraj
# pip is removed from the installed environment: nothing is built or installed at run time.
RUN python -m pip wheel --no-deps --wheel-dir /wheels . \
 && python -m venv /opt/edgetraj \
 && /opt/edgetraj/bin/python -m pip install --constraint constraints.txt /wheels/edgetraj-*.whl \
 && /opt/edgetraj/bin/python -m pip uninstall --yes pip setuptools \
 && /opt/edgetraj/bin/edgetraj --version

# --- train: the core plus torch (CPU wheel), SUMO and the training extras ---------------------
FROM ${PYTHON_IMAGE} AS train
# torch's CPU wheels live on PyTorch's own index; the constraints pin torch==2.13.0, which
# matches its 2.13.0+cpu build. The check below fails the build if a CUDA build slipped in.
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore \
    PATH=/opt/edgetraj/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    EDGETRAJ_CACHE=/tmp/edgetraj-cache
COPY --from=build /wheels /wheels
COPY constraints.txt /tmp/constraints.txt
RUN python -m venv /opt/edgetraj \
 && wheel="$(echo /wheels/edgetraj-*.whl)" \
 && /opt/edgetraj/bin/python -m pip install --constraint /tmp/constraints.txt \
        --extra-index-url "${TORCH_INDEX}" "${wheel}[train,sim]" \
 && /opt/edgetraj/bin/python -c "import torch; assert torch.version.cuda is None, torch.__version__" \
 && rm -rf /wheels /tmp/constraints.txt \
 && useradd --no-log-init --create-home --uid 10001 --user-group edgetraj \
 && install -d -o 10001 -g 10001 /work
USER 10001:10001
WORKDIR /work
ENTRYPOINT ["edgetraj"]
CMD ["--help"]

# --- runtime (default): torch-free core only, non-root ---------------------------------------
FROM ${PYTHON_IMAGE} AS runtime
LABEL org.opencontainers.image.title="edgetraj" \
      org.opencontainers.image.description="Torch-free edgetraj runtime: predict, bench, budget on exported ONNX models" \
      org.opencontainers.image.licenses="Apache-2.0"
ENV PATH=/opt/edgetraj/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    EDGETRAJ_CACHE=/tmp/edgetraj-cache
# uid/gid 10001 (user `edgetraj`); /work is its own so outputs can go there without a mount.
RUN useradd --no-log-init --create-home --uid 10001 --user-group edgetraj \
 && install -d -o 10001 -g 10001 /work
COPY --from=build /opt/edgetraj /opt/edgetraj
# The core must work without torch; fail the build if anything pulled it in.
RUN ! /opt/edgetraj/bin/python -c "import torch" 2>/dev/null \
 && /opt/edgetraj/bin/python -c "import edgetraj.runtime.predictor, edgetraj.runtime.predict"
USER 10001:10001
WORKDIR /work
ENTRYPOINT ["edgetraj"]
CMD ["--help"]
