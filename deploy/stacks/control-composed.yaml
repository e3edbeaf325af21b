# The `control` stack with the simulator and the local planner composed into one process
# (`socnav compose`, one Zenoh session, like a ROS 2 component container): a state reaches the
# planner and its command the sim inside the process. `socnav bench control` measures both.
name: control-composed
summary: realtime sim + local planner in one process + round-trip echo

zenoh:
  router: router
  multicast: false

clock: robot

params:
  listen: ~
  connect: ~
  scenario: ~
  planner: sfm       # a navigator, as --planner everywhere: cnp also sets global_planner
  global_planner: ~  # a global planner whose path the local planner follows (`cnp` in the bench); unset: none
  max_ticks: ~       # ticks before the sim stops
  cpu_latency: ~     # microseconds: hold a PM QoS request (socnav compose --cpu-latency); unset: none

nodes:
  router:
    command: [router, --listen, "{listen}"]
    restart: unless-stopped

  robot:
    command: [compose,
              --service, "sim --scenario {scenario} --timing realtime --participants local-planner,{participants} --answers cmd_vel --max-ticks {max_ticks}",
              --service, "local-planner --planner {planner}"]
    options:
      cpu_latency: [--cpu-latency, "{cpu_latency}"]
    reads: [cmd_vel, state, goal, world/obstacles, world/pedestrians, path, clock]
    writes: [state, goal, world/obstacles, clock, events, cmd_vel, notices]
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
