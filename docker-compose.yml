# Figs. 4-5 (AD-DAT, fig4_ad_dat.toml) as one container per process: a zenoh router, the
# supervisor attaching to six agents and the injector it did not spawn. Every project process
# is a zenoh client of the router (one TCP link each, all traffic through the router), so the
# containers need nothing but the router's name on the compose network.
#
#   docker compose run --build --rm supervisor   # starts the router, agents, injector first
#   docker compose down                          # the router does not stop by itself
#
# The supervisor waits (30 s) for every agent's liveliness, starts the clock, and writes the run
# directory to the named volume `results` (/results/compose/summary.json); its `stop` command
# then ends the agents and the injector (exit 0). Prefer `run` over `up
# --abort-on-container-exit`: that would stop the supervisor as soon as the first agent exits,
# while it is still writing the summary.
# tests/test_compose.py validates this file and runs the same topology as local processes.
name: dat-mesh

x-dat-mesh: &dat-mesh
  build: .
  image: dat-mesh:latest
  init: true
  volumes:
    - ./scenarios:/scenarios:ro
  depends_on:
    - router

services:
  router:
    # zenohd, pinned to the protocol version of the eclipse-zenoh Python package (1.10).
    image: eclipse/zenoh:1.10.2
    init: true
    command: ["-l", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]

  supervisor:
    <<: *dat-mesh
    command: ["run", "/scenarios/fig4_ad_dat.toml", "--router", "tcp/router:7447", "--attach",
              "--mode", "client", "--run-id", "compose", "--out", "/results/compose"]
    volumes:
      - ./scenarios:/scenarios:ro
      - results:/results
    depends_on: [router, injector, agent1, agent2, agent3, agent4, agent5, agent6]

  injector:
    <<: *dat-mesh
    entrypoint: ["dat-mesh-injector"]
    command: ["--scenario", "/scenarios/fig4_ad_dat.toml", "--run", "compose",
              "--connect", "tcp/router:7447", "--mode", "client"]

  agent1:
    <<: *dat-mesh
    entrypoint: ["dat-mesh-agent"]
    command: ["--scenario", "/scenarios/fig4_ad_dat.toml", "--id", "1", "--run", "compose",
              "--connect", "tcp/router:7447", "--mode", "client"]

  agent2:
    <<: *dat-mesh
    entrypoint: ["dat-mesh-agent"]
    command: ["--scenario", "/scenarios/fig4_ad_dat.toml", "--id", "2", "--run", "compose",
              "--connect", "tcp/router:7447", "--mode", "client"]

  agent3:
    <<: *dat-mesh
    entrypoint: ["dat-mesh-agent"]
    command: ["--scenario", "/scenarios/fig4_ad_dat.toml", "--id", "3", "--run", "compose",
              "--connect", "tcp/router:7447", "--mode", "client"]

  agent4:
    <<: *dat-mesh
    entrypoint: ["dat-mesh-agent"]
    command: ["--scenario", "/scenarios/fig4_ad_dat.toml", "--id", "4", "--run", "compose",
              "--connect", "tcp/router:7447", "--mode", "client"]

  agent5:
    <<: *dat-mesh
    entrypoint: ["dat-mesh-agent"]
    command: ["--scenario", "/scenarios/fig4_ad_dat.toml", "--id", "5", "--run", "compose",
              "--connect", "tcp/router:7447", "--mode", "client"]

  agent6:
    <<: *dat-mesh
    entrypoint: ["dat-mesh-agent"]
    command: ["--scenario", "/scenarios/fig4_ad_dat.toml", "--id", "6", "--run", "compose",
              "--connect", "tcp/router:7447", "--mode", "client"]

volumes:
  results:
