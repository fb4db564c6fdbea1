# A sparse human reward label (SOLAR).
std_msgs/Header header
uint8 SUCCESS=1
uint8 FAILURE=0
uint8 label
string source             # e.g. "keyboard"
uint32 episode
