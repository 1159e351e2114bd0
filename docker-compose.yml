# The EAMP stack: a Zenoh router and the four services, one container each.
# Multicast does not cross Docker networks, so every service connects to the router.
#   docker compose up --build --exit-code-from world     # one episode, then all stop
# The world runs one episode and exits; --exit-code-from stops the rest with it and returns
# its status. Ports are published on 127.0.0.1 only: the bus has no authentication, and
# anyone who reaches 7447 can command the robot. Publish on another address only on a
# network you trust, and set EAMP_API_TOKEN before the strategy port is reachable from it.
# Secrets (EAMP_API_TOKEN, the teacher's and the openai gate's keys) come from your shell or
# from a .env file beside this one (git ignores it); never write them in here.
# CPU-only torch comes from TORCH_INDEX_URL (default https://download.pytorch.org/whl/cpu;
# set it empty to take PyPI's, which pulls CUDA).
x-bus: &bus
  EAMP_ZENOH__MODE: client
  EAMP_ZENOH__CONNECT: '["tcp/zenoh:7447"]'
  EAMP_ZENOH__MULTICAST: "false"
  EAMP_ZENOH__NAMESPACE: eamp/robot0
  # the router container may start after a service: wait for it instead of exiting (a
  # restart policy would not help, since --exit-code-from stops the stack at the first exit)
  EAMP_ZENOH__JOIN_TIMEOUT_S: "60"

x-torch: &torch
  TORCH_INDEX_URL: ${TORCH_INDEX_URL-https://download.pytorch.org/whl/cpu}

services:
  zenoh:
    image: eclipse/zenoh:1.10.0
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "127.0.0.1:7447:7447"

  world:
    build: { context: ., dockerfile: services/world/Dockerfile }
    command: ["--scenario", "logistics-hard", "--seed", "0", "--mode", "realtime"]
    environment:
      <<: *bus
      EAMP_WORLD_WAIT_FOR: controller,trigger,strategy
      EAMP_WORLD_START_TIMEOUT_S: "120"
    depends_on: [zenoh]
    # a scenario file of your own: mount it and name it in the command (--scenario /scenarios/x.yaml)
    # volumes: ["./my-scenarios:/scenarios:ro"]

  trigger:
    build: { context: ., dockerfile: services/trigger/Dockerfile, args: *torch }
    command: ["--policy", "pcset", "--backend", "compact", "--latency", "measured"]
    environment:
      <<: *bus
      EAMP_TRIGGER_RATE_HZ: "3"
      EAMP_TRIGGER_OPENAI_API_KEY: ${EAMP_TRIGGER_OPENAI_API_KEY:-}
    depends_on: [zenoh]
    # a gate checkpoint of your own: --checkpoint /models/gate.pt
    # volumes: ["./my-models:/models:ro"]

  strategy:
    build: { context: ., dockerfile: services/strategy/Dockerfile, args: *torch }
    command: ["--host", "0.0.0.0", "--port", "8000", "--backend", "compact"]
    environment:
      <<: *bus
      EAMP_STRATEGY_LATENCY_PROFILE: measured
      EAMP_API_TOKEN: ${EAMP_API_TOKEN:-}
      EAMP_STRATEGY_TEACHER__API_KEY: ${EAMP_STRATEGY_TEACHER__API_KEY:-}
    ports:
      - "127.0.0.1:8000:8000"
    depends_on: [zenoh]
    # a student checkpoint of your own: --checkpoint /models/student.pt
    # volumes: ["./my-models:/models:ro"]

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
