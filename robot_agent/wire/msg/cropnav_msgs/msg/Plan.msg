# One planning cycle: every sampled command sequence, its predicted future and
# its sub-costs, so that a dashboard can draw and explain all of them.
# Arrays are flat and row-major; K = num_samples, H = horizon, C = len(cost_names).
std_msgs/Header header
# Frame of every position below: base_link at the time the plan was made.
string model
uint32 num_samples
uint32 horizon
# Seconds between steps.
float32 dt
# (K, H, 3) predicted positions, m.
float32[] positions
# (K, H, 3) predicted roll, pitch, yaw, rad.
float32[] orientations
# (K, H) predicted bumpiness (variance of z acceleration over 1 s, m^2/s^4).
float32[] bumpiness
# (K, H, 2) commands: speed m/s, steering rad.
float32[] commands
# Names of the sub-costs, e.g. goal, bumpy, ori, z.
string[] cost_names
# (K, C) sub-costs, weighted.
float32[] costs
# (K,) total cost.
float32[] total_cost
# Index of the sequence executed.
int32 chosen
# The goal in the same frame as the positions.
geometry_msgs/Point goal
# Seconds from the camera frame to the plan, inference included.
float32 latency
# K: how many sequences this plan rolled out and costed (num_samples is how many
# of them this message carries). An anytime planner lowers it under load; logs
# recorded before this field existed read 0.
uint32 samples_used
# --- The compact layout (since issue 15): a plan fills the fields below and
# leaves positions, orientations, bumpiness, commands and costs above empty
# (total_cost stays float32); plan_view reads both layouts. K = 1024: ~57 kB
# instead of ~390 kB. What the page draws is carried for every sample; the
# rest of a sample's prediction only for the chosen one.
# Metres per count of positions_q.
float32 position_step
# (K, H, 3) int8: each step's displacement from the one before (the first
# from base_link's origin) in counts of position_step, rounded so that every
# position lies within position_step / 2 of the predicted one; -128: the
# position is not finite.
int8[] positions_q
# (K, H) uint8: bumpiness = (q * bumpiness_step)^2 (a negative prediction reads 0).
float32 bumpiness_step
uint8[] bumpiness_q
# (K, C) sub-costs / cost_scale as IEEE float16 bit patterns.
float32 cost_scale
uint16[] costs_f16
# (K, 2) every sample's first command (speed, steering), float16 bit patterns.
uint16[] command0_f16
# The chosen sample whole: (H, 2) commands and (H, 3) roll, pitch, yaw.
float32[] chosen_commands
float32[] chosen_orientations
