# The EAMP stack: a Zenoh router and the four services, one container each.
# Multicast does not cross Docker networks, so every service connects to the router.
#   docker compose up --build
# Set EAMP_API_TOKEN in your shell to require a bearer token on the strategy REST port.
x-bus: &bus
  EAMP_ZENOH__MODE: client
  EAMP_ZENOH__CONNECT: '["tcp/zenoh:7447"]'
  EAMP_ZENOH__MULTICAST: "false"
  EAMP_ZENOH__NAMESPACE: eamp/robot0

services:
  zenoh:
    image: eclipse/zenoh:1.10.0
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "7447:7447"

  world:
    build: { context: ., dockerfile: services/world/Dockerfile }
    command: ["--scenario", "logistics-hard", "--seed", "0", "--mode", "realtime"]
    environment:
      <<: *bus
      EAMP_WORLD_WAIT_FOR: controller,trigger,strategy
      EAMP_WORLD_START_TIMEOUT_S: "120"
    depends_on: [zenoh]

  trigger:
    build: { context: ., dockerfile: services/trigger/Dockerfile }
    command: ["--policy", "pcset", "--backend", "compact", "--latency", "measured"]
    environment:
      <<: *bus
      EAMP_TRIGGER_RATE_HZ: "3"
    depends_on: [zenoh]

  strategy:
    build: { context: ., dockerfile: services/strategy/Dockerfile }
    command: ["--host", "0.0.0.0", "--port", "8000", "--backend", "compact"]
    environment:
      <<: *bus
      EAMP_STRATEGY_LATENCY_PROFILE: measured
      EAMP_API_TOKEN: ${EAMP_API_TOKEN:-}
    ports:
      - "8000:8000"
    depends_on: [zenoh]

  controller:
    build: { context: ., dockerfile: services/controller/Dockerfile }
    # realtime (as the world above): waits for no lockstep upstream. For a lockstep run give the
    # world --mode lockstep and drop this, so the controller waits for trigger and strategy
    # each tick as `eamp up` and `eamp run` do (otherwise runs are not deterministic)
    command: ["--upstream", ""]
    environment:
      <<: *bus
      EAMP_CONTROLLER_HOLD_S: "3.0"
    depends_on: [zenoh]
