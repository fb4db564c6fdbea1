# What the planner decided for one control step.
std_msgs/Header header    # stamp of the latent the plan was made from
string method             # "cem", "ilqr", "random", "zero"
float64 predicted_return
float64 compute_time      # seconds from latent arrival to command publication
string evidence_id        # the single evidence version this plan used ("" without a model)
float64[] planned_actions # horizon x action_dim, row-major
uint32 action_dim
