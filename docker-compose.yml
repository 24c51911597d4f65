# evfleet on a Zenoh router, one container per service (docs/design.md §8).
# Multicast scouting does not cross Docker networks: every client connects to the router
# explicitly (EVFLEET_CONNECT) and waits for it (connect/timeout_ms = -1, the default).
# Run: docker compose up --build; the aggregator writes its results to ./out/compose.
# The lockstep run starts when the aggregator and pv_feed hold their liveliness tokens.

services:
  router:
    image: evfleet:latest
    build: .
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      - "7447:7447"

  aggregator:
    image: evfleet:latest
    command: ["aggregator", "--case", "pv", "--policy", "greedy", "--out", "/data/run"]
    environment:
      EVFLEET_CONNECT: tcp/router:7447
      EVFLEET_SITE: demo
    depends_on:
      - router
    restart: "no"
    volumes:
      - ./out/compose:/data/run

  pv_feed:
    image: evfleet:latest
    command: ["pv-feed", "--feed-id", "site"]
    environment:
      EVFLEET_CONNECT: tcp/router:7447
      EVFLEET_SITE: demo
    depends_on:
      - router
    restart: "no"

  charger_sim:
    image: evfleet:latest
    command: ["charger-sim", "--days", "1", "--speed", "0", "--wait-for", "aggregator,pv_feed"]
    environment:
      EVFLEET_CONNECT: tcp/router:7447
      EVFLEET_SITE: demo
    depends_on:
      - router
    restart: "no"

  monitor:
    image: evfleet:latest
    command: ["monitor", "--timeout", "600"]
    environment:
      EVFLEET_CONNECT: tcp/router:7447
      EVFLEET_SITE: demo
    depends_on:
      - router
    restart: "no"
    tty: true
