# Figs. 4-5 (AD-DAT, fig4_ad_dat.toml) as one container per process: a one-shot `creds` service
# that generates the run's credentials, the official zenoh router (eclipse/zenoh, zenohd), the
# supervisor attaching to six agents and the injector it did not spawn. Every project process
# is a zenoh client of the router (one mutual-TLS link each, all traffic through the router),
# so the containers need nothing but the router's name on the compose network.
#
#   docker compose run --build --rm supervisor   # creds first, then router, agents, injector
#   docker compose down -v                       # the router does not stop by itself; -v also
#                                                # drops the run's credentials
#
# Secure by default: `creds` runs `dat-mesh creds` into the named volume `creds` (a fresh CA,
# one certificate, key and access-control list per identity, valid for the host name `router`,
# and the router's zenohd configuration, router/zenohd.json5: its TLS inline and its ACL);
# every other service mounts only its own identity directory, read-only, at /identity, and
# speaks mutual TLS to tls/router:7447, where zenohd, started with `-c /identity/zenohd.json5`,
# enforces what each identity may put and receive (default deny). Run `creds` again (`docker
# compose run --rm creds`) for a new run's credentials.
#
# The supervisor waits (30 s) for every agent's liveliness, starts the clock, and writes the run
# directory to the named volume `results` (/results/compose/summary.json); its `stop` command
# then ends the agents and the injector (exit 0). Prefer `run` over `up
# --abort-on-container-exit`: that would stop the supervisor as soon as the first agent exits,
# while it is still writing the summary.
# tests/procs/test_compose.py validates this file and runs the same topology as local
# processes, zenohd's configuration loaded by zenoh's own parser into a router session.
name: dat-mesh

x-dat-mesh: &dat-mesh
  build: .
  image: dat-mesh:latest
  init: true
  depends_on:
    creds:
      condition: service_completed_successfully
    router:
      condition: service_started

services:
  creds:
    build: .
    image: dat-mesh:latest
    init: true
    command: ["creds", "/scenarios/fig4_ad_dat.toml", "--run-id", "compose", "--out", "/creds",
              "--host", "router", "--router-listen", "tls/0.0.0.0:7447"]
    volumes:
      - ./scenarios:/scenarios:ro
      - creds:/creds

  router:
    # the official router; its listener (tls/0.0.0.0:7447, inside the compose network only:
    # the port is not published on the host) and its security are in the file `creds` wrote
    image: eclipse/zenoh:1.10.2
    init: true
    command: ["-c", "/identity/zenohd.json5"]
    volumes:
      - {type: volume, source: creds, target: /identity, read_only: true,
         volume: {subpath: router}}
    depends_on:
      creds:
        condition: service_completed_successfully

  supervisor:
    <<: *dat-mesh
    command: ["run", "/scenarios/fig4_ad_dat.toml", "--router", "tls/router:7447", "--attach",
              "--mode", "client", "--run-id", "compose", "--out", "/results/compose",
              "--identity", "/identity"]
    volumes:
      - ./scenarios:/scenarios:ro
      - {type: volume, source: creds, target: /identity, read_only: true,
         volume: {subpath: supervisor}}
      - results:/results
    depends_on:
      creds:
        condition: service_completed_successfully
      router:
        condition: service_started
      injector:
        condition: service_started
      agent1:
        condition: service_started
      agent2:
        condition: service_started
      agent3:
        condition: service_started
      agent4:
        condition: service_started
      agent5:
        condition: service_started
      agent6:
        condition: service_started

  injector:
    <<: *dat-mesh
    entrypoint: ["dat-mesh-injector"]
    command: ["--scenario", "/scenarios/fig4_ad_dat.toml", "--run", "compose",
              "--connect", "tls/router:7447", "--mode", "client", "--identity", "/identity"]
    volumes:
      - ./scenarios:/scenarios:ro
      - {type: volume, source: creds, target: /identity, read_only: true,
         volume: {subpath: injector}}

  agent1:
    <<: *dat-mesh
    entrypoint: ["dat-mesh-agent"]
    command: ["--scenario", "/scenarios/fig4_ad_dat.toml", "--id", "1", "--run", "compose",
              "--connect", "tls/router:7447", "--mode", "client", "--identity", "/identity"]
    volumes:
      - ./scenarios:/scenarios:ro
      - {type: volume, source: creds, target: /identity, read_only: true,
         volume: {subpath: agent-1}}

  agent2:
    <<: *dat-mesh
    entrypoint: ["dat-mesh-agent"]
    command: ["--scenario", "/scenarios/fig4_ad_dat.toml", "--id", "2", "--run", "compose",
              "--connect", "tls/router:7447", "--mode", "client", "--identity", "/identity"]
    volumes:
      - ./scenarios:/scenarios:ro
      - {type: volume, source: creds, target: /identity, read_only: true,
         volume: {subpath: agent-2}}

  agent3:
    <<: *dat-mesh
    entrypoint: ["dat-mesh-agent"]
    command: ["--scenario", "/scenarios/fig4_ad_dat.toml", "--id", "3", "--run", "compose",
              "--connect", "tls/router:7447", "--mode", "client", "--identity", "/identity"]
    volumes:
      - ./scenarios:/scenarios:ro
      - {type: volume, source: creds, target: /identity, read_only: true,
         volume: {subpath: agent-3}}

  agent4:
    <<: *dat-mesh
    entrypoint: ["dat-mesh-agent"]
    command: ["--scenario", "/scenarios/fig4_ad_dat.toml", "--id", "4", "--run", "compose",
              "--connect", "tls/router:7447", "--mode", "client", "--identity", "/identity"]
    volumes:
      - ./scenarios:/scenarios:ro
      - {type: volume, source: creds, target: /identity, read_only: true,
         volume: {subpath: agent-4}}

  agent5:
    <<: *dat-mesh
    entrypoint: ["dat-mesh-agent"]
    command: ["--scenario", "/scenarios/fig4_ad_dat.toml", "--id", "5", "--run", "compose",
              "--connect", "tls/router:7447", "--mode", "client", "--identity", "/identity"]
    volumes:
      - ./scenarios:/scenarios:ro
      - {type: volume, source: creds, target: /identity, read_only: true,
         volume: {subpath: agent-5}}

  agent6:
    <<: *dat-mesh
    entrypoint: ["dat-mesh-agent"]
    command: ["--scenario", "/scenarios/fig4_ad_dat.toml", "--id", "6", "--run", "compose",
              "--connect", "tls/router:7447", "--mode", "client", "--identity", "/identity"]
    volumes:
      - ./scenarios:/scenarios:ro
      - {type: volume, source: creds, target: /identity, read_only: true,
         volume: {subpath: agent-6}}

volumes:
  results:
  creds:
