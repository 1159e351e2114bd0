# syntax=docker/dockerfile:1
# The strategy service alone. Build from the repository root:
#   docker build -f services/strategy/Dockerfile -t eamp-strategy .
#   docker run --rm -p 127.0.0.1:8000:8000 -e EAMP_ZENOH__CONNECT='["tcp/ROUTER:7447"]' eamp-strategy
# In a container 127.0.0.1 is the container itself: name your Zenoh router in
# EAMP_ZENOH__CONNECT, or add --no-bus for the REST API alone. The image listens on 0.0.0.0
# so that -p reaches it; set EAMP_API_TOKEN when the port is reachable from other machines.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 \
    EAMP_ZENOH__MULTICAST=false EAMP_STRATEGY_HOST=0.0.0.0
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
    if [ -n "$TORCH_INDEX_URL" ]; then pip install --extra-index-url "$TORCH_INDEX_URL" '.[strategy]'; \
    else pip install '.[strategy]'; fi
USER nobody
EXPOSE 8000
ENTRYPOINT ["python", "-m", "services.strategy"]
