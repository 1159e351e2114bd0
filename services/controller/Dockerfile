# The controller service alone. Build from the repository root:
#   docker build -f services/controller/Dockerfile -t eamp-controller .
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 \
    EAMP_ZENOH__MULTICAST=false
# Optional: a pip index that serves CPU-only torch wheels (keeps the image small).
ARG TORCH_INDEX_URL=""
WORKDIR /app
COPY pyproject.toml README.md ./
COPY shared shared
COPY services services
COPY eamp eamp
RUN if [ -n "$TORCH_INDEX_URL" ]; then pip install --no-cache-dir --extra-index-url "$TORCH_INDEX_URL" '.[controller]'; \
    else pip install --no-cache-dir '.[controller]'; fi
USER nobody
ENTRYPOINT ["python", "-m", "services.controller"]
