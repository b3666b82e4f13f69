# A two-machine deployment without the camera: proves the routers, TLS, ACL and the link between
# the robot and the base station before the real pipeline goes on. From the project folder:
#   trailflow deploy certs deploy/smoke.yaml        # once: a CA and a certificate per machine
#   trailflow up deploy/smoke.yaml --machine base      (on the base station)
#   trailflow up deploy/smoke.yaml --machine onboard   (on the robot)
#   TRAILFLOW_ZENOH_CONFIG=deploy/laptop.json5 trailflow hz relay/out   (on the laptop)
# The files deploy/onboard.json5, base.json5 and laptop.json5 are generated from it by
# `trailflow deploy init deploy/smoke.yaml`.
name: smoke
security:
  certs: certs                      # deploy/certs, made by `trailflow deploy certs`
  clients: [laptop]                 # may subscribe to everything, publish only under @ctl
machines:
  onboard:
    listen: [tls/0.0.0.0:7447]
    connect: [tls/base.local:7447]  # the robot calls the base station (its address may change)
    hosts: [robot.local]            # names the others reach it by: its certificate's subjectAltNames
  base:
    listen: [tls/0.0.0.0:7447]
    hosts: [base.local]
operators:
  - id: counter
    uses: runtime.builtins:Counter
    machine: onboard
    params: {count: -1, rate_hz: 10}
  - id: relay
    uses: runtime.builtins:Relay
    machine: onboard
    inputs: {in: {source: counter/out, recover: true}}
    restart: {policy: on-failure, max_restarts: 100}
  - id: sink
    uses: runtime.builtins:FileSink
    machine: base
    inputs: {in: {source: relay/out, recover: true}}
    params: {path: runs/smoke/values.jsonl}
    restart: {policy: on-failure, max_restarts: 100}
