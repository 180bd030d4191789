# The Tri-System runtime as containers: the Brain, Cerebellum and Critic model servers, the orchestrator (Algorithm 1,
# REST control panel, /metrics), a twin robot agent, Prometheus, and Grafana as the optional profile "grafana".
#
#   cd docker && docker compose up --wait                       # a machine with a registry (compose networking)
#   docker compose -f compose.yaml -f compose.host.yaml up --wait   # host networking only (see compose.host.yaml)
#   docker compose --profile grafana up --wait                  # with the provisioned dashboard on 127.0.0.1:3000
#   docker compose -f compose.yaml -f compose.tls.yaml up --wait    # mutual TLS on every gRPC link (README.md)
#
# Variables (shell or a .env file beside this one; README.md in this folder lists them all):
#   TRISYSTEM_IMAGE       image of the five project services (default trisystem:local, built from docker/Dockerfile)
#   BASE                  base image of that build (default python:3.11-slim)
#   TRISYSTEM_BRAIN, TRISYSTEM_CEREBELLUM, TRISYSTEM_CRITIC   host:port the orchestrator calls (defaults: the services)
#   TRISYSTEM_ORCHESTRATOR_LINK   host:port of the agent link the robot agent dials (default orchestrator:8701)
#   TRISYSTEM_BRAIN_BACKEND, TRISYSTEM_CEREBELLUM_BACKEND, TRISYSTEM_CRITIC_BACKEND   backend names
#   TRISYSTEM_TOKEN_FILE  the control-panel bearer token (default ./secrets/trisystem_token; at least 16 characters)
# Every published port is bound to 127.0.0.1 only, and the gRPC links are plaintext unless compose.tls.yaml is added:
# plaintext is for one machine only. To reach the panel remotely, serve it over HTTPS or put a TLS proxy in front.
name: trisystem

x-trisystem: &trisystem
  image: ${TRISYSTEM_IMAGE:-trisystem:local}
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      BASE: ${BASE:-python:3.11-slim}
  # The entry point runs as PID 1 under tini: a Python PID 1 ignores SIGTERM and `down` would wait 30 s.
  init: true
  restart: unless-stopped
  stop_grace_period: 10s

x-model-health: &model-health
  interval: 5s
  # Generous: on a small machine the probe competes with model loading for the CPU.
  timeout: 10s
  retries: 3
  start_period: 300s

services:
  brain:
    <<: *trisystem
    command: ["serve", "brain", "--backend", "${TRISYSTEM_BRAIN_BACKEND:-oracle}",
              "--host", "0.0.0.0", "--port", "8711", "--metrics-port", "9711"]
    ports: ["127.0.0.1:8711:8711", "127.0.0.1:9711:9711"]
    healthcheck:
      <<: *model-health
      test: ["CMD", "python", "/app/docker/healthcheck.py", "grpc", "127.0.0.1:8711"]
    # A real VLM Brain wants a GPU: uncomment (NVIDIA Container Toolkit on the host) and choose a learned backend.
    # deploy:
    #   resources:
    #     reservations:
    #       devices:
    #         - driver: nvidia
    #           count: 1
    #           capabilities: [gpu]

  cerebellum:
    <<: *trisystem
    command: ["serve", "cerebellum", "--backend", "${TRISYSTEM_CEREBELLUM_BACKEND:-scripted}",
              "--host", "0.0.0.0", "--port", "8712", "--metrics-port", "9712"]
    ports: ["127.0.0.1:8712:8712", "127.0.0.1:9712:9712"]
    healthcheck:
      <<: *model-health
      test: ["CMD", "python", "/app/docker/healthcheck.py", "grpc", "127.0.0.1:8712"]
    # deploy:
    #   resources:
    #     reservations:
    #       devices:
    #         - driver: nvidia
    #           count: 1
    #           capabilities: [gpu]

  critic:
    <<: *trisystem
    command: ["serve", "critic", "--backend", "${TRISYSTEM_CRITIC_BACKEND:-florence2}",
              "--host", "0.0.0.0", "--port", "8713", "--metrics-port", "9713"]
    ports: ["127.0.0.1:8713:8713", "127.0.0.1:9713:9713"]
    healthcheck:
      <<: *model-health
      test: ["CMD", "python", "/app/docker/healthcheck.py", "grpc", "127.0.0.1:8713"]
    # Checkpoints: the image carries the repository's models/ under /app/models. For other checkpoints or real
    # weights, mount them read-only and name them in a backend option, e.g. in a compose.override.yaml:
    #   volumes: ["/srv/weights/florence2-base:/weights/florence2-base:ro"]
    #   command: ["serve", "critic", "--backend", "florence2", "--option", "checkpoint=/weights/florence2-base", ...]
    # deploy:
    #   resources:
    #     reservations:
    #       devices:
    #         - driver: nvidia
    #           count: 1
    #           capabilities: [gpu]

  orchestrator:
    <<: *trisystem
    command: ["orchestrator", "--host", "0.0.0.0", "--http-port", "8700", "--link-port", "8701",
              "--brain", "${TRISYSTEM_BRAIN:-brain:8711}",
              "--cerebellum", "${TRISYSTEM_CEREBELLUM:-cerebellum:8712}",
              "--critic", "${TRISYSTEM_CRITIC:-critic:8713}"]
    ports: ["127.0.0.1:8700:8700", "127.0.0.1:8701:8701"]
    # Runs (trace.jsonl, summary.json, video, timeline) land in TRISYSTEM_HOME=/var/lib/trisystem.
    volumes: ["runs:/var/lib/trisystem"]
    secrets:
      # The orchestrator reads its token from $TRISYSTEM_HOME/.trisystem/token.
      - source: trisystem_token
        target: /var/lib/trisystem/.trisystem/token
    healthcheck:
      test: ["CMD", "python", "/app/docker/healthcheck.py", "http", "http://127.0.0.1:8700/api/health"]
      interval: 5s
      timeout: 10s
      retries: 3
      start_period: 60s
    depends_on:
      brain: {condition: service_healthy}
      cerebellum: {condition: service_healthy}
      critic: {condition: service_healthy}

  agent:
    <<: *trisystem
    # The twin by default; on a robot PC this is the hardware agent, dialling out to the orchestrator.
    command: ["agent", "--robot", "twin", "--robot-id", "${TRISYSTEM_ROBOT_ID:-twin-0}",
              "--orchestrator", "${TRISYSTEM_ORCHESTRATOR_LINK:-orchestrator:8701}"]
    depends_on:
      orchestrator: {condition: service_healthy}

  prometheus:
    image: ${PROMETHEUS_IMAGE:-prom/prometheus:v2.53.4}
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus",
              "--web.listen-address=0.0.0.0:9090"]
    init: true
    restart: unless-stopped
    # Scrapes the services by name on the compose network; compose.host.yaml swaps in docker/prometheus/prometheus.yml.
    volumes:
      - ./bridge/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus:/prometheus
    ports: ["127.0.0.1:9090:9090"]
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/ready"]
      interval: 5s
      timeout: 10s
      retries: 3
      start_period: 30s

  grafana:
    profiles: ["grafana"]
    image: ${GRAFANA_IMAGE:-grafana/grafana-oss:11.6.1}
    init: true
    restart: unless-stopped
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./bridge/grafana-datasource.yml:/etc/grafana/provisioning/datasources/prometheus.yml:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports: ["127.0.0.1:3000:3000"]
    depends_on:
      prometheus: {condition: service_healthy}

secrets:
  trisystem_token:
    file: ${TRISYSTEM_TOKEN_FILE:-./secrets/trisystem_token}

volumes:
  runs:
  prometheus:
