# Prometheus scrape config for docker/compose.yaml on a compose network: the services are reached by name.
# With host networking (compose.host.yaml) docker/prometheus/prometheus.yml, which scrapes loopback, is used instead;
# keep the two in step (same jobs, same ports: orchestrator HTTP 8700, each model server's /metrics on port + 1000).
global:
  scrape_interval: 5s
  scrape_timeout: 4s
  evaluation_interval: 5s

scrape_configs:
  - job_name: orchestrator
    static_configs:
      - targets: ["orchestrator:8700"]
  - job_name: brain
    static_configs:
      - targets: ["brain:9711"]
  - job_name: cerebellum
    static_configs:
      - targets: ["cerebellum:9712"]
  - job_name: critic
    static_configs:
      - targets: ["critic:9713"]
