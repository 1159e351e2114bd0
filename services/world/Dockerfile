# The world service alone. Build from the repository root:
#   docker build -f services/world/Dockerfile -t eamp-world .
#   docker run --rm -e EAMP_ZENOH__CONNECT='["tcp/ROUTER:7447"]' eamp-world
# In a container 127.0.0.1 is the container itself: name your Zenoh router in EAMP_ZENOH__CONNECT.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 \
    EAMP_ZENOH__MULTICAST=false
WORKDIR /app
COPY pyproject.toml README.md ./
COPY shared shared
COPY services services
COPY eamp eamp
RUN pip install --no-cache-dir '.[world]'
USER nobody
ENTRYPOINT ["python", "-m", "services.world"]
