# configs/sitl_rovers3.yaml end to end: a Zenoh router, three ArduPilot Rover SITL
# instances (skid-steer), one mavlink_bridge and one controller per rover, and
# `fleet up` (which runs the clock, records runs/sitl/run.mcap and prints the report).
#
#   mkdir -p runs && docker compose up --build --exit-code-from run   # ~45 s of arming, then 120 s of formation
#   fleet report runs/sitl/run.mcap                    # afterwards, on the host (or in the image)
#
# The same with mutual TLS and the access policy (docs/zenoh.md, "Security"; the keystore is made on the host,
# its router certificate naming the service `zenoh`):
#   fleet keys init configs/sitl_rovers3.yaml --out keys --host zenoh
#   docker compose -f docker-compose.yml -f docker-compose.secure.yml up --build --exit-code-from run
#
# Published ports are bound to 127.0.0.1: the router is reachable from this host only (other hosts: bind
# another address here, and use the secure variant).  Zenoh's REST API is off; `--profile rest` adds a
# second zenohd, a client of the router, serving it on 127.0.0.1:8000.
#
# Start order by healthchecks (depends_on: service_healthy): the router once it listens on 7447, each SITL
# once it listens on 5760, then the bridges; the controllers and `fleet up` once the router is up.  The
# checks read /proc/net/tcp (a socket in LISTEN state, `0A`) rather than connect: SITL serves one TCP client,
# and a probe connection would take the bridge's place; nor do they need any tool in the image.
#
# The fleet image runs as the non-root user `fleet` (uid 1000 by default, FLEET_UID/FLEET_GID to match the
# owner of ./runs and ./keys on the host: the keys are mode 0600).
# Services reach each other by name: agents connect to tcp/zenoh:7447, bridges to
# tcp:sitlN:5760 (each SITL container runs instance 0, so its port is 5760; the
# scenario's 127.0.0.1:5760/5770/5780 are replaced with `--url`).
#
# SITL image: there is no official ArduPilot SITL image.  The default, radarku/ardupilot-sitl,
# is a widely used *community* image (github.com/radarku/ardupilot-sitl-docker): it builds
# SITL from ArduPilot's source and starts
#   sim_vehicle.py --vehicle $VEHICLE -I$INSTANCE --custom-location=$LAT,$LON,$ALT,$DIR
#                  -w --frame $MODEL --no-rebuild --no-mavproxy --speedup $SPEEDUP
# listening on TCP 5760.  Its ArduPilot is OLD (its Dockerfile checks out Copter-3.6.7, its
# README says 4.0.3; the rover is still called APMrover2), not the Rover 4.5/4.6 the bridge
# was checked against.  For a current Rover, use an image of your own with the same contract
# (Rover, frame rover-skid, the home from LAT/LON/ALT/DIR, MAVLink on TCP 5760 without
# MAVProxy) and say so in two variables:
#   SITL_IMAGE=you/rover-sitl:4.6 SITL_VEHICLE=Rover docker compose up --build --exit-code-from run
# The default image is amd64 only.
#
# Homes: the scenario's `initial` poses about mavlink.origin (CMAC), heading 90 deg
# (east, theta 0): the followers start on their slots; see configs/sitl_rovers3.yaml.
#
# GCS failsafe: each bridge runs with --configure-failsafe (as the scenario's mavlink.configure_failsafe):
# at start it sets its rover's SYSID_MYGCS to the bridge's system id (245), FS_GCS_ENABLE 1, FS_ACTION 2
# (Hold) and FS_GCS_TIMEOUT 2 s, so a rover whose bridge container dies goes to HOLD by itself
# (docs/sitl.md).  The SITL containers run with -w (parameters wiped at each start).  This old image's
# firmware has no FS_GCS_TIMEOUT (its GCS timeout is a fixed 2 s): the bridge says so and goes on.  All three SITL containers keep
# SYSID_THISMAV 1: each bridge has its own TCP link, so the ids never meet.

x-sitl: &sitl
  image: ${SITL_IMAGE:-radarku/ardupilot-sitl}
  platform: linux/amd64
  tty: true
  init: true
  healthcheck:
    # MAVLink TCP 5760 = 0x1680 listening.
    test: ["CMD-SHELL", "grep -qE '^ *[0-9]+: [0-9A-F]+:1680 [0-9A-F]+:0000 0A' /proc/net/tcp /proc/net/tcp6"]
    interval: 2s
    timeout: 2s
    retries: 60
    start_period: 120s

x-sitl-env: &sitl-env
  VEHICLE: ${SITL_VEHICLE:-APMrover2}
  MODEL: rover-skid
  INSTANCE: "0"
  ALT: "584"
  DIR: "90"
  SPEEDUP: "1"

x-fleet: &fleet
  build: .
  image: fleet-formation:latest
  init: true
  user: "${FLEET_UID:-1000}:${FLEET_GID:-1000}"
  depends_on:
    zenoh: {condition: service_healthy}
  restart: "no"

services:
  zenoh:
    # The official Zenoh router image, the version of the eclipse-zenoh Python package (pyproject.toml):
    # 7447/tcp is the Zenoh protocol.  UDP multicast scouting does not cross Docker networks: every agent
    # connects explicitly, and the router answers no scouting.
    image: eclipse/zenoh:1.10.2
    init: true
    command: ["--no-multicast-scouting"]
    ports:
      - "127.0.0.1:7447:7447/tcp"
    healthcheck:
      # Zenoh TCP 7447 = 0x1D17 listening.
      test: ["CMD-SHELL", "grep -qE '^ *[0-9]+: [0-9A-F]+:1D17 [0-9A-F]+:0000 0A' /proc/net/tcp /proc/net/tcp6"]
      interval: 1s
      timeout: 2s
      retries: 30
      start_period: 10s

  zenoh-rest:
    # Only with `docker compose --profile rest up`: Zenoh's REST API (read and write the fleet's keys over
    # HTTP, no authentication) on 127.0.0.1:8000, from a zenohd that is a client of the router.
    image: eclipse/zenoh:1.10.2
    init: true
    profiles: [rest]
    command: ["--cfg", "mode:\"client\"", "-e", "tcp/zenoh:7447", "--no-multicast-scouting", "--rest-http-port", "8000"]
    ports:
      - "127.0.0.1:8000:8000/tcp"
    depends_on:
      zenoh: {condition: service_healthy}

  sitl0:
    <<: *sitl
    environment: {<<: *sitl-env, LAT: "-35.36326200", LON: "149.16523700"}
  sitl1:
    <<: *sitl
    environment: {<<: *sitl-env, LAT: "-35.36328112", LON: "149.16521366"}
  sitl2:
    <<: *sitl
    environment: {<<: *sitl-env, LAT: "-35.36330024", LON: "149.16519032"}

  bridge-leader:
    <<: *fleet
    depends_on:
      zenoh: {condition: service_healthy}
      sitl0: {condition: service_healthy}
    command: [agent, mavlink_bridge, --scenario, configs/sitl_rovers3.yaml, --name, leader,
              --url, "tcp:sitl0:5760", --configure-failsafe, --connect, tcp/zenoh:7447, --connect-timeout, "30"]
  bridge-f1:
    <<: *fleet
    depends_on:
      zenoh: {condition: service_healthy}
      sitl1: {condition: service_healthy}
    command: [agent, mavlink_bridge, --scenario, configs/sitl_rovers3.yaml, --name, f1,
              --url, "tcp:sitl1:5760", --configure-failsafe, --connect, tcp/zenoh:7447, --connect-timeout, "30"]
  bridge-f2:
    <<: *fleet
    depends_on:
      zenoh: {condition: service_healthy}
      sitl2: {condition: service_healthy}
    command: [agent, mavlink_bridge, --scenario, configs/sitl_rovers3.yaml, --name, f2,
              --url, "tcp:sitl2:5760", --configure-failsafe, --connect, tcp/zenoh:7447, --connect-timeout, "30"]

  ctl-leader:
    <<: *fleet
    command: [agent, leader, --scenario, configs/sitl_rovers3.yaml, --name, leader, --connect, tcp/zenoh:7447, --connect-timeout, "30"]
  ctl-f1:
    <<: *fleet
    command: [agent, follower, --scenario, configs/sitl_rovers3.yaml, --name, f1, --connect, tcp/zenoh:7447, --connect-timeout, "30"]
  ctl-f2:
    <<: *fleet
    command: [agent, follower, --scenario, configs/sitl_rovers3.yaml, --name, f2, --connect, tcp/zenoh:7447, --connect-timeout, "30"]

  run:
    # `--only ""`: start no robot agents here (they are the services above); wait for all of
    # their tokens (the bridges' come once their rovers are GUIDED and armed), send the start,
    # record, and send the stop order after --duration.  The other agents leave by themselves
    # a second after it.
    <<: *fleet
    command: [up, configs/sitl_rovers3.yaml, --only, "", --duration, "120", --out, /app/runs/sitl,
              --plain, --connect, tcp/zenoh:7447, --connect-timeout, "30"]
    volumes:
      - ./runs:/app/runs
