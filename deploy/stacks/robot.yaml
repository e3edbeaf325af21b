# One robot of a fleet on one host: its sim, pedestrians and local planner under its robot id (every
# key under socnav/<robot>/ for a robot other than the default: shared/keys.py), on a router of its
# own that meshes with the other hosts' routers (`peers`). Each host runs `socnav launch` on this
# file with its robot's id; one `socnav recorder --robot A --robot B` anywhere on the mesh records
# every robot. `socnav launch deploy/stacks/robot.yaml --param robot=alpha --param scenario=S.json`.
# A launch stops its router when its episode ends, so the recorder and the routers the others peer
# to must not be a launch's: run those with `socnav router` and launch there with `--skip router`
# and `--param connect=...` (else one robot's end cuts the recorder off the robots still running).
name: robot
summary: one robot (sim + pedestrians + local planner) namespaced by id, on a router meshed with peers

zenoh:
  router: router
  multicast: false

clock: sim

params:
  listen: ~          # this host's router (the launcher: a free tcp/127.0.0.1 port)
  connect: ~         # where this robot's nodes reach it
  peers: []          # the other hosts' routers to mesh with, one --param peers=ENDPOINT each
  robot: robotino    # robot id; robotino (the default) keeps the single-robot keys
  scenario: ~        # scenario or suite file
  scenario_name: ~   # the scenario in a suite
  planner: sfm       # a local planner (a navigator with a global planner is refused: this stack runs none)
  timing: realtime   # realtime or lockstep (deterministic)
  dt: ~              # tick period, s (unset: the sim's default)
  out: ~             # where the sim writes metrics.json, trajectory.npz, trajectory.png
  recording: ~       # a recorder's MCAP file; unset: no recorder (--skip recorder: the sim waits
                     # for one that runs elsewhere)
  record_also: []    # other robots whose sims wait for this recorder (one recorder for a fleet)

nodes:
  router:
    command: [router, --listen, "{listen}", "--connect={peers}"]
    restart: unless-stopped

  recorder:
    when: recording
    command: [recorder, --out, "{recording}", --robot, "{robot}", "--robot={record_also}"]
    reads: ["**"]
    lockstep: true     # the sim waits for it, so recording starts before tick 0
    report: true
    restart: "no"

  sim:
    command: [sim, --robot, "{robot}", --scenario, "{scenario}", --timing, "{timing}",
              --participants, "{participants}", --answers, "{answers}"]
    options:
      scenario_name: [--scenario-name, "{scenario_name}"]
      dt: [--dt, "{dt}"]
      out: [--out, "{out}"]
    reads: [cmd_vel, world/pedestrians]
    writes: [state, goal, world/obstacles, clock, events]
    restart: unless-stopped

  pedestrians:
    command: [pedestrians, --robot, "{robot}", --scenario, "{scenario}", --timing, "{timing}"]
    options:
      scenario_name: [--scenario-name, "{scenario_name}"]
      dt: [--dt, "{dt}"]
    reads: [state, world/obstacles, clock]
    writes: [world/pedestrians]
    lockstep: true
    restart: unless-stopped

  local-planner:
    command: [local-planner, --robot, "{robot}", --planner, "{planner}", --timing, "{timing}"]
    options:
      dt: [--dt, "{dt}"]
    reads: [state, goal, world/obstacles, world/pedestrians, path, clock]
    writes: [cmd_vel, notices]
    lockstep: true
    restart: unless-stopped
