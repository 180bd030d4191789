# Grafana datasource: the Prometheus of docker/prometheus/prometheus.yml (host networking, so loopback).
# The dashboard refers to it by uid.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: trisystem-prometheus
    type: prometheus
    access: proxy
    url: http://127.0.0.1:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 5s
