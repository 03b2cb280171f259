# A ground station with its MQTT broker, Prometheus and Grafana:
#   SWARMCTL_TOKEN=... docker compose -f deploy/compose.yaml up --build
# The vehicles (PX4 or ArduPilot SITL, or real radios bridged to UDP) send MAVLink to this
# host's port 14550. Grafana on http://localhost:3000 (admin / $GRAFANA_ADMIN_PASSWORD)
# opens the provisioned "swarmctl" dashboard; Prometheus on http://localhost:9090.
services:
  mosquitto:
    image: eclipse-mosquitto:2
    ports: ["1883:1883"]
    volumes: ["./mosquitto.conf:/mosquitto/config/mosquitto.conf:ro"]

  swarmctl:
    build: {context: .., dockerfile: deploy/Dockerfile}
    depends_on: [mosquitto]
    network_mode: host          # MAVLink over UDP to SITL instances on this host
    volumes: ["./swarmctl.toml:/etc/swarmctl/swarmctl.toml:ro"]
    environment:
      SWARMCTL_TOKEN: ${SWARMCTL_TOKEN:?set a bearer token for the REST API}

  prometheus:
    image: prom/prometheus:v2.53.0
    depends_on: [swarmctl]
    ports: ["9090:9090"]
    extra_hosts: ["host.docker.internal:host-gateway"]   # swarmctl's API on the host
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus-data:/prometheus

  grafana:
    image: grafana/grafana:11.1.0
    depends_on: [prometheus]
    ports: ["3000:3000"]
    environment:
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/swarmctl.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana

volumes:
  prometheus-data:
  grafana-data:
