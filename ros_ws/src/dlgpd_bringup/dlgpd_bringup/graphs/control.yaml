# Swing-up control from pixels: sim -> latent_encoder -> planner (CEM on gp_dynamics snapshots).
# `dlgpd control` fills in the model, evidence, variant, mode, seeds and the bag path; with
# `dlgpd up control` these defaults run the shipped model on bags/pendulum_evidence.
nodes:
  - name: sim_bridge
    package: sim_bridge
    executable: sim_bridge
    respawn: true         # a respawned sim numbers episodes and runs its clock past the old one
    parameters:
      mode: lockstep
      initial_state: swingup
      episode_frames: 151
      max_episodes: 1     # one trial per ~/reset, idle in between
      autostart: false
      wait_for_recorder: true  # the bag gets the first frame on every topic
      command_timeout: 2.0
  - name: latent_encoder
    package: latent_encoder
    executable: latent_encoder
    respawn: true
    parameters:
      model: models/pendulum
  - name: gp_dynamics
    package: gp_dynamics
    executable: gp_dynamics
    respawn: true
    parameters:
      model: models/pendulum
      bag_root: bags
      evidence: [pendulum_evidence]
      max_rollouts: 50
  - name: planner
    package: planner
    executable: planner
    respawn: true
    parameters:
      policy: cem
  - name: recorder
    package: recording
    executable: recorder
    respawn: true         # a respawned recorder continues the same bag in a new split file
    parameters:
      bag: bags/control-{time}
