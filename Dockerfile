# One multi-target image for every Pirqa service (docker compose picks the target).
#
#   api     the FastAPI server                        pirqa serve
#   worker  projection worker and beat (no torch)     pirqa worker / pirqa beat
#   ml-cpu  inference/training on the CPU             pirqa worker --queues inference
#   gpu     inference/training on an NVIDIA GPU       pirqa worker --queues inference
#
# Every target runs as the unprivileged user "pirqa" (uid 10001).

ARG PYTHON_IMAGE=python:3.11.10-slim-bookworm

FROM ${PYTHON_IMAGE} AS base
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIRQA_DATA_DIR=/var/lib/pirqa \
    PROMETHEUS_MULTIPROC_DIR=/tmp/pirqa-metrics
RUN groupadd --gid 10001 pirqa \
 && useradd --uid 10001 --gid pirqa --create-home --shell /usr/sbin/nologin pirqa \
 && mkdir -p /var/lib/pirqa /tmp/pirqa-metrics /app \
 && chown -R pirqa:pirqa /var/lib/pirqa /tmp/pirqa-metrics
WORKDIR /app
# dependencies first, so that a code change does not reinstall them
COPY pyproject.toml ./
RUN python - <<'PY' > /tmp/requirements.txt
import tomllib
print("\n".join(tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]))
PY
RUN pip install -r /tmp/requirements.txt

FROM base AS app
COPY shared ./shared
COPY services ./services
RUN pip install --no-deps . && python -c "import pirqa.queue, services.api.main"
# Numba's machine code built into the image (pirqa.warmup): a fresh worker's first job loads
# it instead of compiling for 17 s. Generic x86-64 code, so every host can load it; the cache
# folder belongs to the unprivileged user (Numba uses a cache folder only if it can write it).
ENV NUMBA_CACHE_DIR=/var/cache/pirqa/numba \
    NUMBA_CPU_NAME=generic
RUN mkdir -p "$NUMBA_CACHE_DIR" && pirqa warmup && chown -R pirqa:pirqa /var/cache/pirqa

FROM app AS api
USER pirqa
EXPOSE 8000
CMD ["pirqa", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "no"]

FROM app AS worker
USER pirqa
EXPOSE 9101
CMD ["pirqa", "worker", "--queues", "projection", "--metrics-port", "9101"]

# the CPU build of torch, from its own index (never torchvision)
FROM app AS ml-cpu
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
USER pirqa
EXPOSE 9101
CMD ["pirqa", "worker", "--queues", "inference", "--metrics-port", "9101"]

# the CUDA build of torch from PyPI brings its own CUDA runtime; the host gives the driver
FROM app AS gpu
RUN pip install torch==2.13.0
ENV NVIDIA_VISIBLE_DEVICES=all NVIDIA_DRIVER_CAPABILITIES=compute,utility
USER pirqa
EXPOSE 9101
CMD ["pirqa", "worker", "--queues", "inference", "--metrics-port", "9101"]
