# The Prometheus of docker/compose.yaml; the dashboard refers to it by this uid.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: ratebench-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 1s
