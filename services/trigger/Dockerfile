# syntax=docker/dockerfile:1
# The trigger service alone. Build from the repository root:
#   docker build -f services/trigger/Dockerfile -t eamp-trigger .
#   docker run --rm -e EAMP_ZENOH__CONNECT='["tcp/ROUTER:7447"]' eamp-trigger
# In a container 127.0.0.1 is the container itself: name your Zenoh router in EAMP_ZENOH__CONNECT.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 \
    EAMP_ZENOH__MULTICAST=false
# Where pip finds CPU-only torch wheels: PyPI's torch==2.13.0 pulls ~2.7 GB of CUDA packages.
# Build with --build-arg TORCH_INDEX_URL= to take PyPI's (for a GPU), or give a mirror.
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
WORKDIR /app
COPY pyproject.toml README.md ./
COPY shared shared
COPY services services
COPY eamp eamp
# the pip cache outlives the layer: an edit of the code does not download torch again
RUN --mount=type=cache,target=/root/.cache/pip \
    if [ -n "$TORCH_INDEX_URL" ]; then pip install --extra-index-url "$TORCH_INDEX_URL" '.[trigger]'; \
    else pip install '.[trigger]'; fi
USER nobody
ENTRYPOINT ["python", "-m", "services.trigger"]
