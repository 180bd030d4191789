# Prometheus scrape config for the Tri-System runtime.
# Every process runs on one host with host networking (docs/architecture.md, "Deployment"), so the targets are loopback addresses;
# `make observe` (scripts/observe.sh) and docker/compose.yaml use this same file.
# Ports (docs/architecture.md, "Processes and ports"): orchestrator HTTP 8700 (/metrics), each model server's /metrics on its gRPC port + 1000.
# No target labels are added: the metrics carry their own `service` label (trisystem_rpc_seconds{service,method}),
# and a target label of the same name would rename it to `exported_service`. The job name tells the process.
global:
  scrape_interval: 5s
  scrape_timeout: 4s
  evaluation_interval: 5s

scrape_configs:
  - job_name: orchestrator
    static_configs:
      - targets: ["127.0.0.1:8700"]
  - job_name: brain
    static_configs:
      - targets: ["127.0.0.1:9711"]
  - job_name: cerebellum
    static_configs:
      - targets: ["127.0.0.1:9712"]
  - job_name: critic
    static_configs:
      - targets: ["127.0.0.1:9713"]
