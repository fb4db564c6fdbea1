# The evidence the GP models are conditioned on (transient-local; gp_dynamics republishes it every
# heartbeat period, so a planner can tell a live server from a stale latched sample).
string evidence_id
string[] source_bags
uint32 transitions
uint32 rollouts
string checkpoint_id
builtin_interfaces/Time stamp   # when this evidence went into force
string[] variants               # sim variants the transition evidence was recorded on
string posterior                # "sparse" or "exact"
uint32 inducing_points          # per GP, for "sparse"
uint32 refit_steps              # hyperparameter refit steps this version was conditioned after
                                # (0 = the trained hyperparameters; a growth keeps the count)
