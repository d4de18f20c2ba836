# The secure variant of docker-compose.yml: mutual TLS and the access policy derived from the scenario
# (docs/zenoh.md, "Security").  Made on the host, once, its router certificate naming the service `zenoh`:
#
#   fleet keys init configs/sitl_rovers3.yaml --out keys --host zenoh
#   docker compose -f docker-compose.yml -f docker-compose.secure.yml up --build --exit-code-from run
#
# The router takes only TLS clients with a certificate of the keystore's CA and enforces the policy
# (`keys/router.json5`, whose file names are relative to the keystore: zenohd runs in it).  Every agent is a
# client of the router with its own certificate (`--secure /keys`); a peer would bypass the router's checks.
# The keystore is mounted read-only; its keys are mode 0600, so the fleet's containers run as the keystore's
# owner (FLEET_UID/FLEET_GID, 1000 by default).  The REST profile (`zenoh-rest`) is plain TCP: not with this.

x-keys: &keys
  volumes:
    - ./keys:/keys:ro

services:
  zenoh:
    <<: *keys
    working_dir: /keys
    command: ["-c", "/keys/router.json5"]

  bridge-leader:
    <<: *keys
    command: [agent, mavlink_bridge, --scenario, configs/sitl_rovers3.yaml, --name, leader,
              --url, "tcp:sitl0:5760", --connect, tls/zenoh:7447, --connect-timeout, "30", --secure, /keys]
  bridge-f1:
    <<: *keys
    command: [agent, mavlink_bridge, --scenario, configs/sitl_rovers3.yaml, --name, f1,
              --url, "tcp:sitl1:5760", --connect, tls/zenoh:7447, --connect-timeout, "30", --secure, /keys]
  bridge-f2:
    <<: *keys
    command: [agent, mavlink_bridge, --scenario, configs/sitl_rovers3.yaml, --name, f2,
              --url, "tcp:sitl2:5760", --connect, tls/zenoh:7447, --connect-timeout, "30", --secure, /keys]

  ctl-leader:
    <<: *keys
    command: [agent, leader, --scenario, configs/sitl_rovers3.yaml, --name, leader, --connect, tls/zenoh:7447,
              --connect-timeout, "30", --secure, /keys]
  ctl-f1:
    <<: *keys
    command: [agent, follower, --scenario, configs/sitl_rovers3.yaml, --name, f1, --connect, tls/zenoh:7447,
              --connect-timeout, "30", --secure, /keys]
  ctl-f2:
    <<: *keys
    command: [agent, follower, --scenario, configs/sitl_rovers3.yaml, --name, f2, --connect, tls/zenoh:7447,
              --connect-timeout, "30", --secure, /keys]

  run:
    volumes:
      - ./runs:/app/runs
      - ./keys:/keys:ro
    command: [up, configs/sitl_rovers3.yaml, --only, "", --duration, "120", --out, /app/runs/sitl,
              --plain, --connect, tls/zenoh:7447, --connect-timeout, "30", --secure, /keys]
