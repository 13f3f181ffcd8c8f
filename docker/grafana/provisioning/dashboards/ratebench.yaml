# Loads docker/grafana/dashboards/*.json (mounted at /etc/grafana/dashboards).
apiVersion: 1
providers:
  - name: ratebench
    folder: ""
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /etc/grafana/dashboards
      foldersFromFilesStructure: false
