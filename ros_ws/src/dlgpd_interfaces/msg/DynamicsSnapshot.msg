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
