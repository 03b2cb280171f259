# Prometheus scraping swarmctl's /metrics (GET, no token needed), as deploy/compose.yaml
# runs it: swarmctl on the host's network (MAVLink over UDP), Prometheus in a container
# that reaches the host as host.docker.internal. Outside compose, point the target at
# wherever `swarmctl serve --api HOST:PORT` (or `engage --api`) listens.
global:
  scrape_interval: 5s       # the control loop's counters move fast; 5 s keeps rate() smooth
  evaluation_interval: 5s

scrape_configs:
  - job_name: swarmctl
    metrics_path: /metrics
    static_configs:
      - targets: ["host.docker.internal:8080"]
        labels:
          fleet: default    # swarmctl/<fleet>/... on MQTT: one job per service instance
