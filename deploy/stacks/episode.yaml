# One episode of the robot among people: the simulator, the pedestrians, a local planner, and
# optionally a global planner (its path goes to the local planner) and the recorder.
# Used by `socnav run --distributed` (lockstep), `socnav demo` and `socnav goldens` (with the
# recorder), the tests, and docker-compose.yml (`socnav stack compose deploy/stacks/episode.yaml`).
# `socnav stack graph deploy/stacks/episode.yaml` draws the dataflow.
name: episode
summary: sim + pedestrians + local planner (+ global planner) (+ recorder)

# Every node but the router is a Zenoh client of the router, multicast off: each message goes
# node -> router -> node, so every node reaches every other one from its start.
zenoh:
  router: router
  multicast: false

# The node that runs the episode: it waits for the lockstep nodes (their liveliness, and in
# lockstep timing their answers to every tick: {participants} and {answers}, computed from the
# lockstep flags and the writes) and its exit ends the run.
clock: sim

# Every parameter the commands use, with its default; ~ means unset: a `when` node or an `options`
# entry naming an unset parameter is left out, a command naming one is an error.
params:
  listen: ~          # the router's endpoint (the launcher: a free tcp/127.0.0.1 port)
  connect: ~         # where the other nodes reach it
  scenario: ~        # scenario or suite file
  scenario_name: ~   # the scenario in a suite
  planner: sfm       # a navigator, as --planner everywhere (`socnav planners`): cnp runs the global CNP and
                     # cnp-switch-fallback; the launcher resolves it into the local planner and global_planner
  navigator: ~       # the name metrics.json gives what drives: follows from planner (a value given must agree)
  global_planner: ~  # global planner for a local planner alone; unset: none
  timing: lockstep   # lockstep (deterministic) or realtime
  dt: ~              # tick period, s (unset: the sim's default)
  out: ~             # where the sim writes metrics.json, trajectory.npz, trajectory.png
  recording: ~       # the recorder's MCAP file; unset: no recorder
  metadata: []       # NAME=VALUE pairs the recorder stores in the file
  certs: ~           # the secure profile (deploy/secure/): a directory made by `socnav certs make`; every
                     # node then reaches the router over mutual TLS with its own certificate and the router
                     # enforces deploy/secure/acl.yaml (listen and connect must be tls/ endpoints)

# Each node's reads and writes (shared/topics.py names) are those its service declares (a test holds
# them equal); deploy/secure/acl.yaml is generated from them: `socnav stack acl deploy/stacks/episode.yaml`.
nodes:
  router:
    command: [router, --listen, "{listen}"]
    options:
      certs: [--tls-ca, "{certs}/ca.pem", --tls-cert, "{certs}/router.pem", --tls-key, "{certs}/router.key",
              --acl, deploy/secure/acl.yaml]
    restart: unless-stopped

  recorder:
    when: recording
    command: [recorder, --out, "{recording}", "--metadata={metadata}"]
    options:
      certs: [--tls-ca, "{certs}/ca.pem", --tls-cert, "{certs}/recorder.pem", --tls-key, "{certs}/recorder.key",
              --acl, deploy/secure/acl.yaml]   # every key the ACL lets anyone write (see its header)
    reads: ["**"]
    lockstep: true     # the sim waits for it, so recording starts before tick 0
    report: true       # its last stdout line is a JSON report; stopped after the others
    restart: "no"

  sim:
    command: [sim, --scenario, "{scenario}", --timing, "{timing}", --participants, "{participants}",
              --answers, "{answers}"]
    options:
      navigator: [--planner, "{navigator}"]
      scenario_name: [--scenario-name, "{scenario_name}"]
      dt: [--dt, "{dt}"]
      out: [--out, "{out}"]
      certs: [--tls-ca, "{certs}/ca.pem", --tls-cert, "{certs}/sim.pem", --tls-key, "{certs}/sim.key"]
    reads: [cmd_vel, world/pedestrians]
    writes: [state, goal, world/obstacles, clock, events]
    restart: unless-stopped

  pedestrians:
    command: [pedestrians, --scenario, "{scenario}", --timing, "{timing}"]
    options:
      scenario_name: [--scenario-name, "{scenario_name}"]
      dt: [--dt, "{dt}"]
      certs: [--tls-ca, "{certs}/ca.pem", --tls-cert, "{certs}/pedestrians.pem", --tls-key, "{certs}/pedestrians.key"]
    reads: [state, world/obstacles, clock]
    writes: [world/pedestrians]
    lockstep: true
    restart: unless-stopped

  local-planner:
    command: [local-planner, --planner, "{planner}", --timing, "{timing}"]
    options:
      dt: [--dt, "{dt}"]
      global_planner: [--path]   # wait for the global planner's path of every tick
      certs: [--tls-ca, "{certs}/ca.pem", --tls-cert, "{certs}/local-planner.pem", --tls-key, "{certs}/local-planner.key"]
    reads: [state, goal, world/obstacles, world/pedestrians, path, clock]
    writes: [cmd_vel, notices]
    lockstep: true
    restart: unless-stopped

  global-planner:
    when: global_planner
    command: [global-planner, --planner, "{global_planner}", --timing, "{timing}"]
    options:
      dt: [--dt, "{dt}"]
      certs: [--tls-ca, "{certs}/ca.pem", --tls-cert, "{certs}/global-planner.pem", --tls-key, "{certs}/global-planner.key"]
    reads: [state, goal, world/obstacles, clock]
    writes: [path]
    lockstep: true
    restart: unless-stopped

# docker-compose.yml is generated from this file: the values below, one image (built by the
# router's service, named by the others), the router's port published, the scenarios and
# recordings mounted, health checks from liveliness; nodes with a profile start only with
# `docker compose --profile NAME up` and the sim does not wait for them. ${VARIABLE:-default}
# is left for compose to fill in from the environment. One episode ends the stack (`up
# --abort-on-container-exit --exit-code-from sim`); SOCNAV_RESTART=always loops episodes.
compose:
  params:
    listen: tcp/0.0.0.0:7447
    connect: tcp/router:7447
    scenario: /scenarios/${SOCNAV_SCENARIO:-one-obstacle.json}
    planner: ${SOCNAV_PLANNER:-sfm}
    global_planner: ${SOCNAV_GLOBAL_PLANNER:-cnp}
    timing: ${SOCNAV_TIMING:-realtime}
    out: /recordings/${SOCNAV_EPISODE:-episode}
    recording: /recordings/${SOCNAV_RECORDING:-session.mcap}
  profiles:
    recorder: record
  # In compose a node that exits 0 has been told to stop (the episode ended, `down`): only a
  # failure restarts one; the sim restarts (the next episode) only when asked.
  restart:
    router: on-failure
    sim: ${SOCNAV_RESTART:-no}
    pedestrians: on-failure
    local-planner: on-failure
    global-planner: on-failure
  variants:
    # Another local planner: `--profile alt-planner up --scale local-planner=0` drives with it
    # instead; started beside a running stack after `stop local-planner`, it takes over.
    local-planner-alt:
      node: local-planner
      profile: alt-planner
      params: {planner: "${SOCNAV_ALT_PLANNER:-dwa}"}
  ports:
    router: ["${SOCNAV_PORT:-7447}:7447"]
  environment:
    SOCNAV_ZENOH_CONFIG: /opt/socnav/deploy/zenoh/client.json5
  volumes:
    - ${SOCNAV_SCENARIOS:-./deploy/scenarios}:/scenarios:ro
    - ${SOCNAV_RECORDINGS:-./recordings}:/recordings
