# Host networking, for machines whose container engine runs without a bridge network (such as the CI machine of this
# project: a private dockerd with --bridge=none, docs/architecture.md, "Deployment"). Use it on top of compose.yaml:
#
#   docker compose -f compose.yaml -f compose.host.yaml up --wait
#
# Every process shares the host's network stack, so each binds 127.0.0.1 only and finds the others on loopback at the
# default ports (8700/8701 orchestrator, 8711-8713 model servers, 9711-9713 their /metrics, 9090 Prometheus); nothing
# is published because nothing needs to be. The TRISYSTEM_* address variables of compose.yaml still apply.
# Prometheus is built from Debian's package (docker/Dockerfile.prometheus) on the same BASE as the project image.

# (`ports: !reset []` is written out per service: a YAML merge key does not carry the tag.)
x-host: &host
  network_mode: host

services:
  brain:
    <<: *host
    ports: !reset []
    command: ["serve", "brain", "--backend", "${TRISYSTEM_BRAIN_BACKEND:-oracle}",
              "--host", "127.0.0.1", "--port", "8711", "--metrics-port", "9711"]

  cerebellum:
    <<: *host
    ports: !reset []
    command: ["serve", "cerebellum", "--backend", "${TRISYSTEM_CEREBELLUM_BACKEND:-scripted}",
              "--host", "127.0.0.1", "--port", "8712", "--metrics-port", "9712"]

  critic:
    <<: *host
    ports: !reset []
    command: ["serve", "critic", "--backend", "${TRISYSTEM_CRITIC_BACKEND:-florence2}",
              "--host", "127.0.0.1", "--port", "8713", "--metrics-port", "9713"]

  orchestrator:
    <<: *host
    ports: !reset []
    command: ["orchestrator", "--host", "127.0.0.1", "--http-port", "8700", "--link-port", "8701",
              "--brain", "${TRISYSTEM_BRAIN:-127.0.0.1:8711}",
              "--cerebellum", "${TRISYSTEM_CEREBELLUM:-127.0.0.1:8712}",
              "--critic", "${TRISYSTEM_CRITIC:-127.0.0.1:8713}"]

  agent:
    <<: *host
    ports: !reset []
    command: ["agent", "--robot", "twin", "--robot-id", "${TRISYSTEM_ROBOT_ID:-twin-0}",
              "--orchestrator", "${TRISYSTEM_ORCHESTRATOR_LINK:-127.0.0.1:8701}"]

  prometheus:
    <<: *host
    ports: !reset []
    image: ${PROMETHEUS_IMAGE:-trisystem-prometheus:local}
    build:
      context: .
      dockerfile: Dockerfile.prometheus
      args:
        BASE: ${BASE:-debian:bookworm-slim}
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus",
              "--web.listen-address=127.0.0.1:9090"]
    volumes: !override
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus:/prometheus
    healthcheck:
      # Debian's image has bash but neither wget nor curl: an HTTP request through bash's /dev/tcp.
      test: ["CMD", "bash", "-c",
             "exec 3<>/dev/tcp/127.0.0.1/9090 && printf 'GET /-/ready HTTP/1.0\\r\\n\\r\\n' >&3 && grep -q ' 200 ' <&3"]

  grafana:
    <<: *host
    ports: !reset []
    image: ${GRAFANA_IMAGE:-grafana/grafana-oss:11.6.1}
    environment:
      GF_SERVER_HTTP_ADDR: 127.0.0.1
    volumes: !override
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
