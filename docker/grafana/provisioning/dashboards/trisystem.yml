# Grafana dashboard provider: loads every JSON under /var/lib/grafana/dashboards
# (mount docker/grafana/dashboards there).
apiVersion: 1
providers:
  - name: trisystem
    folder: Tri-System
    type: file
    disableDeletion: true
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards
      foldersFromFilesStructure: false
