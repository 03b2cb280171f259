# A ground station with its MQTT broker. The vehicles (PX4 or ArduPilot SITL, or real
# radios bridged to UDP) send MAVLink to this host's port 14550.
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
