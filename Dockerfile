# Container image of the mcu-bridge daemon.
#
# Build:   docker build -t mcu-bridge .
# Run (hardware, bridge reachable from the host and the LAN on port 7447):
#   docker run --rm --device /dev/lgdxrobot2 \
#     -v "$PWD/config/mcu-bridge.toml:/etc/mcu-bridge/mcu-bridge.toml:ro" \
#     -e MCU_BRIDGE_PORT=/dev/lgdxrobot2 \
#     -e MCU_BRIDGE_LISTEN=tcp/0.0.0.0:7447 -p 7447:7447 \
#     mcu-bridge
# Run (demo, no hardware):
#   docker run --rm -e MCU_BRIDGE_LISTEN=tcp/0.0.0.0:7447 -p 127.0.0.1:7447:7447 \
#     mcu-bridge --config /etc/mcu-bridge/mcu-bridge.toml --simulate
# With a router: see compose.yaml.
#
# Networking: the daemon's default is to listen on tcp/127.0.0.1:7447, which
# inside a container is the container's own loopback: nothing outside the
# container can reach it. To be reachable from other containers or through
# -p, the bridge must listen on 0.0.0.0 (MCU_BRIDGE_LISTEN=tcp/0.0.0.0:7447,
# or `listen` in the mounted TOML), or connect out to a router in client
# mode (compose.yaml). The image does not change the daemon's default.
#
# Serial port: pass the device with --device. Set MCU_BRIDGE_PORT to its path
# in the container: port = "auto" scans USB ids in /sys, which names the
# host's /dev/ttyACMn, not necessarily present in the container. The user
# below is in the image's "dialout" group (GID 20, as on Debian and Ubuntu
# hosts); if the host's device group has another GID, add it with
# `--group-add <gid>` (compose: group_add).

FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# Unprivileged user; dialout may open the serial port.
RUN groupadd --system mcu-bridge \
 && useradd --system --gid mcu-bridge --groups dialout --no-create-home \
            --home-dir /nonexistent --shell /usr/sbin/nologin mcu-bridge

WORKDIR /src
COPY pyproject.toml README.md ./
COPY mcu_bridge ./mcu_bridge
# With the ros2 extra, so `run --ros2` works in the image (pure Python + numpy).
RUN pip install --no-cache-dir '.[ros2]' \
 && cd / && rm -rf /src

# Default configuration (every option at its default). Mount your own over it:
#   -v ./my-bridge.toml:/etc/mcu-bridge/mcu-bridge.toml:ro
COPY config/mcu-bridge.toml /etc/mcu-bridge/mcu-bridge.toml

WORKDIR /
USER mcu-bridge

EXPOSE 7447/tcp

# The bridge stops the robot, withdraws its Zenoh tokens and exits 0 on SIGTERM.
STOPSIGNAL SIGTERM

# Healthy = the bridge answers its Zenoh status query (whether or not the MCU
# is plugged in: see "state" in the status). `mcu-bridge status` connects to
# tcp/127.0.0.1:7447, where the bridge listens by default (also when it
# listens on tcp/0.0.0.0:7447). If the configuration listens elsewhere, or
# the bridge runs in client mode (a Zenoh client does not accept sessions
# from other clients), the healthcheck needs --connect with a reachable
# endpoint of the bridge or of its router, as in compose.yaml:
#   healthcheck: { test: ["CMD", "mcu-bridge", "status", "--connect", "tcp/router:7447", "--timeout", "3"] }
HEALTHCHECK --interval=30s --timeout=10s --start-period=15s --retries=3 \
    CMD ["mcu-bridge", "status", "--timeout", "3"]

ENTRYPOINT ["mcu-bridge", "run"]
CMD ["--config", "/etc/mcu-bridge/mcu-bridge.toml"]
