# Random exploration in lockstep: sim_bridge, the random planner and the recorder.
# `dlgpd explore` fills in episodes, seed, variant and the bag path.
nodes:
  - name: sim_bridge
    package: sim_bridge
    executable: sim_bridge
    parameters:
      mode: lockstep
      initial_state: random
      episode_frames: 30
      autostart: false
      wait_for_recorder: true  # the bag gets the first frame on every topic
      command_timeout: 2.0
      recorder_lag_max: 200  # a slow (loaded) recorder paces the sim instead of losing frames
  - name: planner
    package: planner
    executable: planner
    parameters:
      policy: random
  - name: recorder
    package: recording
    executable: recorder
    parameters:
      bag: bags/explore
