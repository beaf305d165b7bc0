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
