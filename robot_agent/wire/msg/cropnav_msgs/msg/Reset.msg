# Reset the (simulated) world. use_seed false keeps the current world.
bool use_seed
uint32 world_seed
