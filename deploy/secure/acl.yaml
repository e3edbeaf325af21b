# The router's access control in the secure profile: Zenoh's `access_control` section (eclipse-zenoh
# 1.10), loaded by `socnav router --acl deploy/secure/acl.yaml`. Every client reaches the router over
# mutual TLS; a subject is the common name of the certificate it presented (made by `socnav certs
# make`, one per identity below). Anything not allowed here is denied, including everything from a
# certificate whose name no subject lists.
#
# Flows are seen from the router: `ingress` is what a client sends it, `egress` what it forwards to a
# client. Publishing key K takes `put` ingress on K and `declare_subscriber` egress on K: a Zenoh
# client sends a sample only once the router has told it a subscriber exists, so an identity that may
# not publish on K is never told of K's subscribers and its own session drops what it writes there;
# whatever reaches the router anyway is dropped at ingress. The router forwards a subscriber only to
# an identity whose rule holds its whole key expression, so a recorder on `socnav/**` would hear only
# keys some other node subscribes to exactly: under this file the recorder subscribes to every key
# expression some identity may put on (`socnav recorder --acl`). Subscribing to K takes
# `declare_subscriber` ingress and `put` egress on K. A liveliness token takes `liveliness_token`
# ingress on its own key only (no service can pose as another); the sim watches them
# (`declare_liveliness_subscriber` ingress, `liveliness_token` egress).
#
# Keys (shared/keys.py): `socnav/<robot>/{state,cmd_vel,goal,path,events}`, a service's notices at
# `socnav/<robot>/events/<service>` (only the local planner has any); the default robot's
# world, clock, liveliness and status at `socnav/{world/*,clock,alive/*,status/*}`, any other robot's under
# `socnav/<robot>/`, so each world key is listed in both forms.
enabled: true
default_permission: deny

rules:
  # sim: the robot's state, goal and events, the obstacles and the clock; it follows cmd_vel and
  # the pedestrians and waits for the participants' liveliness.
  - id: sim-publishes
    messages: [put]
    flows: [ingress]
    permission: allow
    key_exprs: &sim_writes [socnav/*/state, socnav/*/goal, socnav/*/events, socnav/world/obstacles,
                            socnav/*/world/obstacles, socnav/clock, socnav/*/clock]
  - id: sim-finds-subscribers
    messages: [declare_subscriber]
    flows: [egress]
    permission: allow
    key_exprs: *sim_writes
  - id: sim-subscribes
    messages: [declare_subscriber]
    flows: [ingress]
    permission: allow
    key_exprs: &sim_reads [socnav/*/cmd_vel, socnav/world/pedestrians, socnav/*/world/pedestrians]
  - id: sim-receives
    messages: [put]
    flows: [egress]
    permission: allow
    key_exprs: *sim_reads
  - id: sim-watches-liveliness
    messages: [declare_liveliness_subscriber]
    flows: [ingress]
    permission: allow
    key_exprs: &alive_all [socnav/alive/*, socnav/*/alive/*]
  - id: sim-sees-liveliness
    messages: [liveliness_token]
    flows: [egress]
    permission: allow
    key_exprs: *alive_all
  - id: sim-alive
    messages: [liveliness_token]
    flows: [ingress]
    permission: allow
    key_exprs: &alive_sim [socnav/alive/sim, socnav/*/alive/sim]
  # the participants watch the sim's token: a restarted sim resets them (shared.node)
  - id: watches-the-sim
    messages: [declare_liveliness_subscriber]
    flows: [ingress]
    permission: allow
    key_exprs: *alive_sim
  - id: sees-the-sim
    messages: [liveliness_token]
    flows: [egress]
    permission: allow
    key_exprs: *alive_sim

  # pedestrians: the crowd, from the robot's state, the obstacles and the clock.
  - id: pedestrians-publishes
    messages: [put]
    flows: [ingress]
    permission: allow
    key_exprs: &pedestrians_writes [socnav/world/pedestrians, socnav/*/world/pedestrians]
  - id: pedestrians-finds-subscribers
    messages: [declare_subscriber]
    flows: [egress]
    permission: allow
    key_exprs: *pedestrians_writes
  - id: pedestrians-subscribes
    messages: [declare_subscriber]
    flows: [ingress]
    permission: allow
    key_exprs: &pedestrians_reads [socnav/*/state, socnav/world/obstacles, socnav/*/world/obstacles,
                                   socnav/clock, socnav/*/clock]
  - id: pedestrians-receives
    messages: [put]
    flows: [egress]
    permission: allow
    key_exprs: *pedestrians_reads
  - id: pedestrians-alive
    messages: [liveliness_token]
    flows: [ingress]
    permission: allow
    key_exprs: [socnav/alive/pedestrians, socnav/*/alive/pedestrians]

  # local planner: the only identity that may drive the robot (cmd_vel); it says on its notice key
  # when it keeps the last path of a global planner that went away (whose token it watches). The
  # router forwards a subscriber only to an identity whose rule includes the subscriber's whole key
  # expression, so it is told of those to every service's notices (`events/*`, as the launcher and
  # `socnav bus echo` subscribe): it still may put only on its own.
  - id: local-planner-publishes
    messages: [put]
    flows: [ingress]
    permission: allow
    key_exprs: [socnav/*/cmd_vel, socnav/*/events/local-planner]
  - id: local-planner-finds-subscribers
    messages: [declare_subscriber]
    flows: [egress]
    permission: allow
    key_exprs: [socnav/*/cmd_vel, socnav/*/events/*]
  - id: local-planner-subscribes
    messages: [declare_subscriber]
    flows: [ingress]
    permission: allow
    key_exprs: &local_planner_reads [socnav/*/state, socnav/*/goal, socnav/*/path, socnav/world/obstacles,
                                     socnav/*/world/obstacles, socnav/world/pedestrians,
                                     socnav/*/world/pedestrians, socnav/clock, socnav/*/clock]
  - id: local-planner-receives
    messages: [put]
    flows: [egress]
    permission: allow
    key_exprs: *local_planner_reads
  - id: local-planner-alive
    messages: [liveliness_token]
    flows: [ingress]
    permission: allow
    key_exprs: [socnav/alive/local-planner, socnav/*/alive/local-planner]
  - id: local-planner-watches-the-global-planner
    messages: [declare_liveliness_subscriber]
    flows: [ingress]
    permission: allow
    key_exprs: &alive_global_planner [socnav/alive/global-planner, socnav/*/alive/global-planner]
  - id: local-planner-sees-the-global-planner
    messages: [liveliness_token]
    flows: [egress]
    permission: allow
    key_exprs: *alive_global_planner

  # global planner: the path, from the state, goal, obstacles and clock.
  - id: global-planner-publishes
    messages: [put]
    flows: [ingress]
    permission: allow
    key_exprs: &global_planner_writes [socnav/*/path]
  - id: global-planner-finds-subscribers
    messages: [declare_subscriber]
    flows: [egress]
    permission: allow
    key_exprs: *global_planner_writes
  - id: global-planner-subscribes
    messages: [declare_subscriber]
    flows: [ingress]
    permission: allow
    key_exprs: &global_planner_reads [socnav/*/state, socnav/*/goal, socnav/world/obstacles,
                                      socnav/*/world/obstacles, socnav/clock, socnav/*/clock]
  - id: global-planner-receives
    messages: [put]
    flows: [egress]
    permission: allow
    key_exprs: *global_planner_reads
  - id: global-planner-alive
    messages: [liveliness_token]
    flows: [ingress]
    permission: allow
    key_exprs: *alive_global_planner

  # recorder: subscribes to everything and publishes nothing (its token tells the sim it is ready).
  - id: subscribes-to-everything
    messages: [declare_subscriber]
    flows: [ingress]
    permission: allow
    key_exprs: [socnav/**]
  - id: receives-everything
    messages: [put]
    flows: [egress]
    permission: allow
    key_exprs: [socnav/**]
  - id: recorder-alive
    messages: [liveliness_token]
    flows: [ingress]
    permission: allow
    key_exprs: [socnav/alive/recorder, socnav/*/alive/recorder]

  # status: every identity publishes its own input counters (shared.status) and nothing else there;
  # the recorder's are the only thing it publishes.
  - id: sim-status
    messages: [put]
    flows: [ingress]
    permission: allow
    key_exprs: &sim_status [socnav/status/sim, socnav/*/status/sim]
  - id: sim-status-subscribers
    messages: [declare_subscriber]
    flows: [egress]
    permission: allow
    key_exprs: *sim_status
  - id: pedestrians-status
    messages: [put]
    flows: [ingress]
    permission: allow
    key_exprs: &pedestrians_status [socnav/status/pedestrians, socnav/*/status/pedestrians]
  - id: pedestrians-status-subscribers
    messages: [declare_subscriber]
    flows: [egress]
    permission: allow
    key_exprs: *pedestrians_status
  - id: local-planner-status
    messages: [put]
    flows: [ingress]
    permission: allow
    key_exprs: &local_planner_status [socnav/status/local-planner, socnav/*/status/local-planner]
  - id: local-planner-status-subscribers
    messages: [declare_subscriber]
    flows: [egress]
    permission: allow
    key_exprs: *local_planner_status
  - id: global-planner-status
    messages: [put]
    flows: [ingress]
    permission: allow
    key_exprs: &global_planner_status [socnav/status/global-planner, socnav/*/status/global-planner]
  - id: global-planner-status-subscribers
    messages: [declare_subscriber]
    flows: [egress]
    permission: allow
    key_exprs: *global_planner_status
  - id: recorder-status
    messages: [put]
    flows: [ingress]
    permission: allow
    key_exprs: &recorder_status [socnav/status/recorder, socnav/*/status/recorder]
  - id: recorder-status-subscribers
    messages: [declare_subscriber]
    flows: [egress]
    permission: allow
    key_exprs: *recorder_status

  # monitor: read-only tools (the launcher's observer of events, `socnav bus echo|alive`, the
  # compose health checks): subscribes, sees liveliness, asks the router for its guard report.
  - id: monitor-watches-liveliness
    messages: [declare_liveliness_subscriber, liveliness_query]
    flows: [ingress]
    permission: allow
    key_exprs: [socnav/**]
  - id: monitor-sees-liveliness
    messages: [liveliness_token, reply]
    flows: [egress]
    permission: allow
    key_exprs: [socnav/**]
  - id: monitor-asks-the-router
    messages: [query]
    flows: [ingress]
    permission: allow
    key_exprs: [socnav-diag/router/**]
  - id: monitor-hears-the-router
    messages: [reply]
    flows: [egress]
    permission: allow
    key_exprs: [socnav-diag/router/**]

subjects:
  - {id: sim, cert_common_names: [sim]}
  - {id: pedestrians, cert_common_names: [pedestrians]}
  - {id: local-planner, cert_common_names: [local-planner]}
  - {id: global-planner, cert_common_names: [global-planner]}
  - {id: recorder, cert_common_names: [recorder]}
  - {id: monitor, cert_common_names: [monitor]}

policies:
  - id: sim
    subjects: [sim]
    rules: [sim-publishes, sim-finds-subscribers, sim-subscribes, sim-receives, sim-watches-liveliness,
            sim-sees-liveliness, sim-alive, sim-status, sim-status-subscribers]
  - id: pedestrians
    subjects: [pedestrians]
    rules: [pedestrians-publishes, pedestrians-finds-subscribers, pedestrians-subscribes, pedestrians-receives,
            pedestrians-alive, watches-the-sim, sees-the-sim, pedestrians-status, pedestrians-status-subscribers]
  - id: local-planner
    subjects: [local-planner]
    rules: [local-planner-publishes, local-planner-finds-subscribers, local-planner-subscribes,
            local-planner-receives, local-planner-alive, local-planner-watches-the-global-planner,
            local-planner-sees-the-global-planner, watches-the-sim, sees-the-sim, local-planner-status,
            local-planner-status-subscribers]
  - id: global-planner
    subjects: [global-planner]
    rules: [global-planner-publishes, global-planner-finds-subscribers, global-planner-subscribes,
            global-planner-receives, global-planner-alive, watches-the-sim, sees-the-sim, global-planner-status,
            global-planner-status-subscribers]
  - id: recorder
    subjects: [recorder]
    rules: [subscribes-to-everything, receives-everything, recorder-alive, recorder-status, recorder-status-subscribers]
  - id: monitor
    subjects: [monitor]
    rules: [subscribes-to-everything, receives-everything, monitor-watches-liveliness, monitor-sees-liveliness,
            monitor-asks-the-router, monitor-hears-the-router]
