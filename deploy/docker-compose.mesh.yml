# Two sites over a mesh of two production Zenoh routers (docs/deploy.md), profile "mesh":
#   docker compose -f deploy/docker-compose.mesh.yml --profile mesh up --build
# zenohd-a and zenohd-b run the eclipse/zenoh image on the JSON5 files next to this one (the same files
# `evfleet router --zenoh-config` takes). Site north lives on zenohd-a and lists zenohd-b after it: its
# services fail over when zenohd-a goes. Site south lives on zenohd-b only. Results in ./out/mesh/<site>.
# On several machines, run one router per machine and each site's services on its own (docs/deploy.md).

x-evfleet: &evfleet
  image: evfleet:latest
  build: ..
  restart: "no"
  profiles: ["mesh"]

services:
  zenohd-a:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenohd-a.json5:/etc/zenoh/router.json5:ro
    ports:
      - "7447:7447"
    profiles: ["mesh"]

  zenohd-b:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenohd-b.json5:/etc/zenoh/router.json5:ro
    ports:
      - "7448:7447"
    depends_on: [zenohd-a]
    profiles: ["mesh"]

  north-aggregator:
    <<: *evfleet
    command: ["aggregator", "--case", "load", "--policy", "greedy", "--out", "/data/run"]
    environment: &north
      EVFLEET_CONNECT: tcp/zenohd-a:7447,tcp/zenohd-b:7447
      EVFLEET_SITE: north
    depends_on: [zenohd-a, zenohd-b]
    volumes:
      - ../out/mesh/north:/data/run

  north-pv-feed:
    <<: *evfleet
    command: ["pv-feed", "--feed-id", "site"]
    environment: *north
    depends_on: [zenohd-a, zenohd-b]

  north-charger-sim:
    <<: *evfleet
    command: ["charger-sim", "--days", "1", "--speed", "0", "--case", "load", "--wait-for", "aggregator,pv_feed"]
    environment: *north
    depends_on: [zenohd-a, zenohd-b]

  south-aggregator:
    <<: *evfleet
    command: ["aggregator", "--case", "pv", "--policy", "greedy", "--evs", "40", "--out", "/data/run"]
    environment: &south
      EVFLEET_CONNECT: tcp/zenohd-b:7447
      EVFLEET_SITE: south
    depends_on: [zenohd-b]
    volumes:
      - ../out/mesh/south:/data/run

  south-pv-feed:
    <<: *evfleet
    command: ["pv-feed", "--feed-id", "site", "--evs", "40"]
    environment: *south
    depends_on: [zenohd-b]

  south-charger-sim:
    <<: *evfleet
    command: ["charger-sim", "--days", "1", "--speed", "0", "--case", "pv", "--evs", "40",
              "--wait-for", "aggregator,pv_feed"]
    environment: *south
    depends_on: [zenohd-b]

  monitor:
    <<: *evfleet
    command: ["monitor", "--site", "*", "--timeout", "600"]
    environment:
      EVFLEET_CONNECT: tcp/zenohd-b:7447,tcp/zenohd-a:7447
    depends_on: [zenohd-a, zenohd-b]
    tty: true
