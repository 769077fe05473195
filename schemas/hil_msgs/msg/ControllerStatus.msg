# One control step of a controller, published once per step on <ns>/controller/status.
std_msgs/Header header

# Controller name, e.g. "baornn".
string controller

# Step counter since the controller started.
uint64 iteration

# Objective g = ||x_r - x_hat||^2 at the configuration kept after the step (m^2, eq. 8).
float64 objective

# Antenna length lambda_k (rad, eq. 16) and step size delta_k (rad, eq. 17).
float64 antenna_length
float64 step_size

# Whether the step's new configuration was kept (eq. 15).
bool accepted

# Arm motions this step commanded (3 or 4 for BAORNN), the wall time the step took (s), and the part
# of it the controller spent computing, in-process, between measurements (s).
uint32 motions
float64 duration
float64 compute_time

# Objective at the left and right antennae and at the new configuration (m^2; NaN if not measured).
float64 g_left
float64 g_right
float64 g_new
