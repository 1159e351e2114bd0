# The controller service alone. Build from the repository root:
#   docker build -f services/controller/Dockerfile -t eamp-controller .
#   docker run --rm -e EAMP_ZENOH__CONNECT='["tcp/ROUTER:7447"]' eamp-controller
# In a container 127.0.0.1 is the container itself: name your Zenoh router in EAMP_ZENOH__CONNECT.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 \
    EAMP_ZENOH__MULTICAST=false
# gcc compiles the solver once at build time (fatrop_jit); without it the controller falls back
# to the interpreted, bit-identical fatrop
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*
ENV EAMP_CONTROLLER_JIT_CACHE_DIR=/app/.jit-cache
WORKDIR /app
COPY pyproject.toml README.md ./
COPY shared shared
COPY services services
COPY eamp eamp
RUN pip install --no-cache-dir '.[controller]'
# the cache belongs to the user the service runs as (it may compile another solver later)
RUN python -m services.controller --build-solver && chown -R nobody:nogroup /app/.jit-cache
USER nobody
ENTRYPOINT ["python", "-m", "services.controller"]
