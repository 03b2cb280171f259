# Grafana dashboard provisioning: every JSON file in the mounted dashboards folder.
apiVersion: 1
providers:
  - name: swarmctl
    folder: swarmctl
    type: file
    disableDeletion: true
    allowUiUpdates: false
    options:
      path: /etc/grafana/dashboards
