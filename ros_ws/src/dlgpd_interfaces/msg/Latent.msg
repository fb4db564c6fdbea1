# Latent state inferred from the two newest camera frames.
std_msgs/Header header    # stamp of the newest frame
float32[] mean
float32[] std
string model_id
