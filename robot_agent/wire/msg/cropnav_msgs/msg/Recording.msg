# Start (true) or stop (false) recording an episode of every topic.
bool start
# Free-text label stored in the episode's metadata.
string label
