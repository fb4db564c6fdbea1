# One evidence version of the GP transition and reward models, as planners evaluate it.
# Published by gp_dynamics on ~/snapshot (transient-local, keep last 1) whenever the evidence
# changes; a planner makes each plan from exactly one snapshot, so no plan mixes versions.
std_msgs/Header header
string evidence_id
string checkpoint_id
string posterior          # "sparse" (projected-process mean on inducing points) or "exact"
uint32 latent_dim
uint32 action_dim
GPMeans transition        # latent_dim GPs, identity prior: next state mean
GPMeans reward            # one GP, constant prior: reward mean
string reward_source      # "dense" (plan on the reward GP) or "labels" (plan on success_model)
string success_model      # reward "labels": the success model as gp_dynamics.success JSON
                          # (SuccessModel.to_dict); the reward GP is then not evaluated
string value               # terminal value as gp_dynamics.value JSON (ValueFunction.to_dict), added
                           # by planners at each plan's final state; "" = none
