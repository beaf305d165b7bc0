# Override for docker/test: no registry here, so the router is our own image
# running `tubecast router`; everything uses host networking on loopback.
services:
  router:
    image: tubecast:local
    entrypoint: ["tubecast", "router"]
    command: ["--listen", "tcp/127.0.0.1:${TUBECAST_TEST_PORT:-17447}"]
    network_mode: host
    ports: !reset []
  tubecast:
    network_mode: host
    environment:
      TUBECAST_CONNECT: tcp/127.0.0.1:${TUBECAST_TEST_PORT:-17447}
      TUBECAST_LISTEN: ""
  loadgen:
    network_mode: host
    command: ["--connect", "tcp/127.0.0.1:${TUBECAST_TEST_PORT:-17447}", "--mode", "client",
              "--agents", "2", "--obstacles", "10", "--duration", "8"]
  shard-0: &shard
    network_mode: host
    environment: &shard-env
      TUBECAST_CONNECT: tcp/127.0.0.1:${TUBECAST_TEST_PORT:-17447}
      TUBECAST_LISTEN: ""
      TUBECAST_NAMESPACE: sharded
      TUBECAST_SHARDS: "0"
  shard-1:
    <<: *shard
    environment: {<<: *shard-env, TUBECAST_SHARDS: "1"}
  shard-2:
    <<: *shard
    environment: {<<: *shard-env, TUBECAST_SHARDS: "2"}
  shard-3:
    <<: *shard
    environment: {<<: *shard-env, TUBECAST_SHARDS: "3"}
