# socnav as services on one Zenoh network. `docker compose up` runs the SFM expert in realtime on
# the example scenario, following the global CNP's path; `docker compose --profile record up` also
# records the session to recordings/session.mcap. Services are Zenoh clients of one router
# (eclipse/zenoh); any planner can be swapped by replacing its service (same keys), or run on
# another host that connects to the router's port 7447.
x-socnav: &socnav
  build:
    context: .
    dockerfile: deploy/Dockerfile
  image: socnav:latest
  restart: unless-stopped
  depends_on: [router]
  environment:
    SOCNAV_ZENOH_MODE: client
    SOCNAV_ZENOH_CONNECT: tcp/router:7447
    SOCNAV_ZENOH_NO_MULTICAST: "1"
  volumes:
    - ./deploy/scenarios:/scenarios:ro
    - ./recordings:/recordings

services:
  router:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    command: ["--no-multicast-scouting", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["7447:7447"]

  sim:
    <<: *socnav
    command: ["sim", "--scenario", "/scenarios/one-obstacle.json", "--timing", "realtime"]

  pedestrians:
    <<: *socnav
    command: ["pedestrians", "--scenario", "/scenarios/one-obstacle.json"]

  local-planner:
    <<: *socnav
    command: ["local-planner", "--planner", "sfm"]

  global-planner:
    <<: *socnav
    command: ["global-planner", "--planner", "cnp"]

  recorder:
    <<: *socnav
    profiles: ["record"]
    restart: "no"
    command: ["recorder", "--out", "/recordings/session.mcap"]
