# Latent state inferred from the two newest camera frames.
std_msgs/Header header    # stamp of the newest frame
float32[] mean            # normalised encoder mean (the space the GP models live in)
float32[] std             # encoder std in the same normalised units
string model_id           # checkpoint id of the encoder
uint32 episode            # sim episode of the newest frame (from sim/step; 0 without it)
uint32 step               # frame index within the episode; 0 = first frame (history was reset)
