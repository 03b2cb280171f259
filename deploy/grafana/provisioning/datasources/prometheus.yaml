# Grafana datasource provisioning: the Prometheus of deploy/compose.yaml.
# The dashboard (grafana/dashboards/swarmctl.json) refers to this uid.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: swarmctl-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    jsonData:
      timeInterval: 5s        # the scrape interval of deploy/prometheus.yml
