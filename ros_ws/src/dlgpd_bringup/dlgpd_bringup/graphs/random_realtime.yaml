# A long-running graph for `dlgpd up`: the pendulum in real time, driven by the random policy.
nodes:
  - name: sim_bridge
    package: sim_bridge
    executable: sim_bridge
    respawn: true
    parameters:
      mode: realtime
      initial_state: swingup
      episode_frames: 151
      wait_for_subscribers: 1
  - name: planner
    package: planner
    executable: planner
    respawn: true
    parameters:
      policy: random
