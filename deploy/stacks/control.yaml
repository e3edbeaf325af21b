# A realtime control loop for `socnav bench control`: the simulator steps on the wall clock and a
# local planner answers each state; a `socnav bus pong` echoes round-trip probes. The bench's
# observer joins the router as one more client.
name: control
summary: realtime sim + local planner + round-trip echo

zenoh:
  router: router
  multicast: false

clock: sim

params:
  listen: ~
  connect: ~
  scenario: ~
  planner: sfm       # a navigator, as --planner everywhere: cnp also sets global_planner
  global_planner: ~  # a global planner whose path the local planner follows (`cnp` in the bench); unset: none
  max_ticks: ~       # ticks before the sim stops

nodes:
  router:
    command: [router, --listen, "{listen}"]
    restart: unless-stopped

  sim:
    command: [sim, --scenario, "{scenario}", --timing, realtime, --participants, "{participants}",
              --answers, "{answers}", --max-ticks, "{max_ticks}"]
    reads: [cmd_vel, world/pedestrians]
    writes: [state, goal, world/obstacles, clock, events]
    restart: unless-stopped

  local-planner:
    command: [local-planner, --planner, "{planner}"]
    reads: [state, goal, world/obstacles, world/pedestrians, path, clock]
    writes: [cmd_vel, notices]
    lockstep: true     # the sim waits for it before the first tick
    restart: unless-stopped

  pong:
    command: [bus, pong]
    reads: [diag/ping]
    writes: [diag/pong]
    restart: unless-stopped

  global-planner:
    when: global_planner
    command: [global-planner, --planner, "{global_planner}"]
    reads: [state, goal, world/obstacles, clock]
    writes: [path]
    lockstep: true     # the sim waits for it before the first tick
    restart: unless-stopped
