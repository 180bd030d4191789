# Grafana datasource for docker/compose.yaml on a compose network (Prometheus by service name). It replaces
# docker/grafana/provisioning/datasources/prometheus.yml, which points at loopback for host networking; same uid.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: trisystem-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 5s
