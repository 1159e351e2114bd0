# The controller service alone. Build from the repository root:
#   docker build -f services/controller/Dockerfile -t eamp-controller .
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 \
    EAMP_ZENOH__MULTICAST=false
# Optional: a pip index that serves CPU-only torch wheels (keeps the image small).
ARG TORCH_INDEX_URL=""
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
RUN if [ -n "$TORCH_INDEX_URL" ]; then pip install --no-cache-dir --extra-index-url "$TORCH_INDEX_URL" '.[controller]'; \
    else pip install --no-cache-dir '.[controller]'; fi
# the cache belongs to the user the service runs as (it may compile another solver later)
RUN python -m services.controller --build-solver && chown -R nobody:nogroup /app/.jit-cache
USER nobody
ENTRYPOINT ["python", "-m", "services.controller"]
