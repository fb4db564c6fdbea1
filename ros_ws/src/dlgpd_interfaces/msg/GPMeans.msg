# Posterior means of G GPs on one input space, ready to evaluate:
#   mean_g(x) = prior_g(x) + sum_n weights[g, n] * exp(-|x / lengthscale[g] - points[g, n]|^2 / 2)
uint32 num_gps
uint32 input_dim          # latent_dim + action_dim; a query is [state, action]
uint32 num_points         # N per GP (evidence points, or inducing points for a sparse posterior)
float64[] lengthscale     # G x input_dim, row-major
float64[] points          # G x N x input_dim: evidence/inducing inputs divided by lengthscale[g]
float64[] weights         # G x N: outputscale * alpha (zero for padding)
string prior              # "identity" (GP g adds x[g]) or "constant"
float64[] constant        # G values for prior "constant"; empty otherwise
