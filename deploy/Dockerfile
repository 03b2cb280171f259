# swarmctl ground station, CPU build. Build from the repository root:
#   docker build -f deploy/Dockerfile -t swarmctl .
FROM python:3.11-slim-bookworm
WORKDIR /opt/swarmctl
COPY pyproject.toml constraints.txt README.md ./
COPY swarmcore ./swarmcore
COPY sitl_mock ./sitl_mock
COPY policy ./policy
COPY swarmctl ./swarmctl
# The CPU wheel of torch keeps the image small; constraints.txt pins the version.
RUN pip install --no-cache-dir --index-url https://download.pytorch.org/whl/cpu "torch==2.13.0" \
 && pip install --no-cache-dir -c constraints.txt .
# MAVLink from the vehicles (QGroundControl-style shared port) and the REST API.
EXPOSE 14550/udp 8080/tcp
USER nobody
ENTRYPOINT ["swarmctl"]
# A non-loopback API bind is refused without a token: set SWARMCTL_TOKEN.
CMD ["serve", "--config", "/etc/swarmctl/swarmctl.toml", "--api", "0.0.0.0:8080"]
