# One simulation step, published after the effort for the step was applied.
# header.stamp is the sim time t_k of the state shown in the camera frame stamped t_k.
std_msgs/Header header
uint32 episode            # episode id, increasing from 0 within one sim_bridge run
uint32 step               # k: frame index within the episode, 0 = first frame after reset
float64[] effort          # effort applied over [t_k, t_k+1] after sanitising; empty if no step followed
float64 reward            # r(s_k, a_k) on the pre-step state; 0 when effort is empty
bool episode_end          # true on the last frame of the episode (no step follows it)
bool truncated            # episode_end was forced early (reset request or shutdown)
string task               # e.g. "pendulum"
string variant            # e.g. "standard", "mass_1.5", "inverted_action"
uint32 command_timeouts   # lockstep: commands that did not arrive in time so far (cumulative)
