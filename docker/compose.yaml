# A zenoh router, two tubecast replicas in client mode behind it, and an
# optional load generator:  docker compose -f docker/compose.yaml up -d
# The "sharded" profile adds a sharded service in a namespace of its own: four
# shards (the quarters of a 20 km square) of two replicas each, behind the same
# router:  docker compose -f docker/compose.yaml --profile sharded up -d
# Fleets connect to the router: tcp/<host>:7447. Nothing here authenticates: the
# router has no login and no ACL (see docs/containers.md).
name: tubecast

services:
  router:
    image: eclipse/zenoh:1.10.2  # the zenoh release matching eclipse-zenoh 1.10.2
    command: ["--no-multicast-scouting", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      - "7447:7447"
    restart: unless-stopped

  tubecast:
    image: tubecast:local
    build:
      context: ..
      dockerfile: docker/Dockerfile
    environment:
      TUBECAST_MODE: client
      TUBECAST_CONNECT: tcp/router:7447
      TUBECAST_LISTEN: ""  # behind the router: no listener of its own (the image's default)
      TUBECAST_LOG: INFO
      # Prometheus metrics: set TUBECAST_METRICS_PORT: "9464" and scrape each replica's
      # tubecast:9464/metrics from a Prometheus on this network (docs/reliability.md)
    depends_on:
      - router
    deploy:
      replicas: 2
    restart: unless-stopped
    stop_grace_period: 10s

  shard-0: &shard
    image: tubecast:local
    environment: &shard-env
      TUBECAST_MODE: client
      TUBECAST_CONNECT: tcp/router:7447
      TUBECAST_LISTEN: ""
      TUBECAST_NAMESPACE: sharded
      TUBECAST_TILING: "-10000,-10000,20000,8"
      TUBECAST_SHARDS: "0"
    depends_on:
      - router
    deploy:
      replicas: 2
    profiles: ["sharded"]
    restart: unless-stopped
    stop_grace_period: 10s
  shard-1:
    <<: *shard
    environment: {<<: *shard-env, TUBECAST_SHARDS: "1"}
  shard-2:
    <<: *shard
    environment: {<<: *shard-env, TUBECAST_SHARDS: "2"}
  shard-3:
    <<: *shard
    environment: {<<: *shard-env, TUBECAST_SHARDS: "3"}

  loadgen:
    image: tubecast:local
    entrypoint: ["tubecast", "loadtest"]
    command: ["--connect", "tcp/router:7447", "--mode", "client", "--agents", "4",
              "--obstacles", "20", "--duration", "20"]
    depends_on:
      tubecast:
        condition: service_healthy
    profiles: ["load"]
    restart: "no"
