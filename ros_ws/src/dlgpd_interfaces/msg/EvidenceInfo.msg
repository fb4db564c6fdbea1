# The evidence the GP models are conditioned on (latched, transient-local).
string evidence_id
string[] source_bags
uint32 transitions
uint32 rollouts
string checkpoint_id
builtin_interfaces/Time stamp
