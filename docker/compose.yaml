# Console + zenoh router (+ the simulated Fetch with the "sim" profile), one machine or several.
#
#   docker compose -f docker/compose.yaml --profile sim up --build    # everything, simulated robot
#   docker compose -f docker/compose.yaml up --build                  # router + console (real robot)
#
# Every zenoh session here is a client of the router; scouting is off everywhere. A real ROS 2
# robot joins by running zenoh-bridge-ros2dds connected to the router (docker/README.md).
# Variables you may set (shell or a .env file beside this file):
#   ZENOH_VERSION      tag of the eclipse/zenoh router image (default 1.10.2, the 1.x protocol
#                      is what the eclipse-zenoh Python package speaks)
#   HRT1_ROBOT_PREFIX  robot key prefix (default fetch)
#   HRT1_CONSOLE_PORT  host port of the operator console (default 8000)
#   HRT1_ROUTER_PORT   host port of the router, for robots on other machines (default 7447)

services:
  router:
    image: eclipse/zenoh:${ZENOH_VERSION:-1.10.2}
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "${HRT1_ROUTER_PORT:-7447}:7447"
    restart: unless-stopped

  console:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: hrt1
    depends_on: [router]
    environment:
      HRT1_ROBOT_PREFIX: ${HRT1_ROBOT_PREFIX:-fetch}
      HRT1_ZENOH_MODE: client
      HRT1_ZENOH_CONNECT: tcp/router:7447
    # the console verb (server issue); it reads the HRT1_* variables for its robot connection
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "${HRT1_CONSOLE_PORT:-8000}:8000"
    volumes:
      - ../runs:/opt/hrt1/runs
    restart: unless-stopped

  sim-robot:
    profiles: ["sim"]
    build:
      context: ..
      dockerfile: docker/Dockerfile.sim
    image: hrt1-sim
    depends_on: [router]
    environment:
      HRT1_ROBOT_PREFIX: ${HRT1_ROBOT_PREFIX:-fetch}
      HRT1_ZENOH_MODE: client
      HRT1_ZENOH_CONNECT: tcp/router:7447
    command: ["--camera-fps", "10", "--task", "box_on_plate", "--odom-noise", "0.01"]
    restart: unless-stopped
