# softsmith on a robot: one container per service, all clients of one Python Zenoh router - the deployment
# of `softsmith up --devices real` spread over containers (docs/lab-deployment.md).
#
#   docker compose build
#   SOFTSMITH_TRACKER_DEVICE=/dev/ttyUSB0 SOFTSMITH_SERVO_DEVICE=/dev/ttyUSB1 docker compose up
#
# - Endpoints come from the environment (SOFTSMITH_ZENOH_MODE / _CONNECT / _LISTEN): every service is a
#   client of tcp/router:7447; multicast scouting is off everywhere (softsmith's default), nothing scouts.
# - Every process, the router included, reads config/zenoh-stack.json5 (in the image; written from
#   deploy.stack.stack_zenoh_config, as `softsmith up` writes runs/<id>/zenoh.json5): 16 transmit
#   batches per priority instead of Zenoh's 2, without which samples were dropped under load (docs/lab-deployment.md),
#   and a lost router retried every 20-250 ms.
# - Health: `softsmith alive SERVICE` passes when the service's liveliness token is on the router (the
#   router's own check opens a client session to it).
# - Devices: the host's tracker and servo adapters appear in their containers as /dev/softsmith-tracker
#   and /dev/softsmith-servos. Set the FTDI latency timer to 1 ms on the host (a udev rule): /sys is
#   read-only in a container, so the servo driver cannot do it there and says so in its log.
# - Calibration: SOFTSMITH_DEVICES_CONFIG names the TOML with the [servos] and [tracker] tables
#   (default config/emulated.toml, the simulated arm's; give your robot's). ./config is mounted read-only.
# - Viewer: viz shares the host's network, so its web viewer (9090) and gRPC server (9876) are on the
#   host's 127.0.0.1 - it binds loopback only, and a port published from a container would not reach a
#   loopback-bound server. It reaches the router through the router's published port.
# - The recorder writes ./runs/softsmith.mcap (./runs must be writable by uid 1000).
# - Nothing sends a RunControl here: the tracker streams from the start and the controller follows its
#   configured trajectory. `softsmith up` (on one machine) is the way to run the experiment protocol.
#
# The file keeps to plain YAML that YAML 1.1 and 1.2 read alike (no anchors, no nulls, values quoted where
# the two would differ): tests/deploy/test_compose.py reads it with PyYAML, refusing anything else, and checks every
# command and endpoint.

name: softsmith

services:
  router:
    build: .
    image: softsmith:latest
    command: ["router"]
    environment:
      SOFTSMITH_ZENOH_CONFIG_FILE: "/app/config/zenoh-stack.json5"
      SOFTSMITH_ZENOH_LISTEN: "tcp/0.0.0.0:7447"
    ports:
      - "127.0.0.1:7447:7447"
    healthcheck:
      test: ["CMD", "softsmith", "alive", "--connect", "tcp/127.0.0.1:7447"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 10s
    restart: unless-stopped

  tracker:
    build: .
    image: softsmith:latest
    command: ["tracker", "--robot", "${SOFTSMITH_ROBOT:-arm0}",
              "--config", "${SOFTSMITH_DEVICES_CONFIG:-config/emulated.toml}",
              "--set", "tracker.aurora.port=/dev/softsmith-tracker"]
    environment:
      SOFTSMITH_ZENOH_CONFIG_FILE: "/app/config/zenoh-stack.json5"
      SOFTSMITH_ZENOH_MODE: "client"
      SOFTSMITH_ZENOH_CONNECT: "tcp/router:7447"
    devices:
      - "${SOFTSMITH_TRACKER_DEVICE:-/dev/ttyUSB0}:/dev/softsmith-tracker"
    volumes:
      - "./config:/app/config:ro"
    healthcheck:
      test: ["CMD", "softsmith", "alive", "--robot", "${SOFTSMITH_ROBOT:-arm0}", "tracker"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 30s
    depends_on:
      router:
        condition: service_healthy
    restart: unless-stopped

  servos:
    build: .
    image: softsmith:latest
    command: ["servos", "--robot", "${SOFTSMITH_ROBOT:-arm0}",
              "--config", "${SOFTSMITH_DEVICES_CONFIG:-config/emulated.toml}",
              "--set", "servos.bus.port=/dev/softsmith-servos"]
    environment:
      SOFTSMITH_ZENOH_CONFIG_FILE: "/app/config/zenoh-stack.json5"
      SOFTSMITH_ZENOH_MODE: "client"
      SOFTSMITH_ZENOH_CONNECT: "tcp/router:7447"
    devices:
      - "${SOFTSMITH_SERVO_DEVICE:-/dev/ttyUSB1}:/dev/softsmith-servos"
    volumes:
      - "./config:/app/config:ro"
    healthcheck:
      test: ["CMD", "softsmith", "alive", "--robot", "${SOFTSMITH_ROBOT:-arm0}", "servos"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 30s
    depends_on:
      router:
        condition: service_healthy
    stop_grace_period: 15s   # torque off on SIGTERM before the container is killed
    restart: unless-stopped

  predictor:
    build: .
    image: softsmith:latest
    command: ["predictor", "--robot", "${SOFTSMITH_ROBOT:-arm0}", "--method", "${SOFTSMITH_METHOD:-ldn3}"]
    environment:
      SOFTSMITH_ZENOH_CONFIG_FILE: "/app/config/zenoh-stack.json5"
      SOFTSMITH_ZENOH_MODE: "client"
      SOFTSMITH_ZENOH_CONNECT: "tcp/router:7447"
    volumes:
      - "./config:/app/config:ro"
    healthcheck:
      test: ["CMD", "softsmith", "alive", "--robot", "${SOFTSMITH_ROBOT:-arm0}", "predictor"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 90s     # the first start compiles the numba kernels
    depends_on:
      router:
        condition: service_healthy
    restart: unless-stopped

  controller:
    build: .
    image: softsmith:latest
    command: ["controller", "--robot", "${SOFTSMITH_ROBOT:-arm0}", "--gain", "${SOFTSMITH_GAIN:-medium}",
              "--method", "${SOFTSMITH_METHOD:-ldn3}"]
    environment:
      SOFTSMITH_ZENOH_CONFIG_FILE: "/app/config/zenoh-stack.json5"
      SOFTSMITH_ZENOH_MODE: "client"
      SOFTSMITH_ZENOH_CONNECT: "tcp/router:7447"
    volumes:
      - "./config:/app/config:ro"
    healthcheck:
      test: ["CMD", "softsmith", "alive", "--robot", "${SOFTSMITH_ROBOT:-arm0}", "controller"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 60s
    depends_on:
      router:
        condition: service_healthy
    restart: unless-stopped

  recorder:
    build: .
    image: softsmith:latest
    command: ["recorder", "--robot", "${SOFTSMITH_ROBOT:-arm0}", "--out", "/data/softsmith.mcap"]
    environment:
      SOFTSMITH_ZENOH_CONFIG_FILE: "/app/config/zenoh-stack.json5"
      SOFTSMITH_ZENOH_MODE: "client"
      SOFTSMITH_ZENOH_CONNECT: "tcp/router:7447"
    volumes:
      - "./runs:/data"
    healthcheck:
      test: ["CMD", "softsmith", "alive", "--robot", "${SOFTSMITH_ROBOT:-arm0}", "recorder"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 30s
    depends_on:
      router:
        condition: service_healthy
    restart: unless-stopped

  viz:
    build: .
    image: softsmith:latest
    command: ["viz", "--robot", "${SOFTSMITH_ROBOT:-arm0}", "--serve", "--web-port", "9090",
              "--grpc-port", "9876", "--rrd", "/data/softsmith.rrd"]
    network_mode: host
    environment:
      SOFTSMITH_ZENOH_CONFIG_FILE: "/app/config/zenoh-stack.json5"
      SOFTSMITH_ZENOH_MODE: "client"
      SOFTSMITH_ZENOH_CONNECT: "tcp/127.0.0.1:7447"
    volumes:
      - "./runs:/data"
    healthcheck:
      test: ["CMD", "softsmith", "alive", "--robot", "${SOFTSMITH_ROBOT:-arm0}", "viz"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 30s
    depends_on:
      router:
        condition: service_healthy
    restart: unless-stopped
