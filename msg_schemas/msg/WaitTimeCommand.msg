# The wait time the controller commands for wait k, with the plan and its predicted cost.
# The press ends wait k at (start of wait k) + the latest valid wait_time_s; a command that comes
# too late, is out of bounds, NaN, or for another workpiece or stroke is rejected and the press's
# safe default applies.

std_msgs/Header header           # stamp: stamp of the input (contour) the plan was computed from
string workpiece_id              # billet the command is for
uint8 stroke_index               # k: this command sets wait k (the wait after stroke k), 1..3
float64 wait_time_s              # wt_k to apply, s

float64[] planned_wait_times_s   # the remaining plan wt_k..wt_3, s (first element = wait_time_s)
float64 predicted_cost           # J = violations + k * sum of normalized waits, -
float64 predicted_violations     # predicted nodes of field A whose final grain size exceeds the limit
float64 predicted_wait_cost      # k * sum of normalized wait times, -
float32 predicted_max_grain_size_um  # largest predicted final grain size in field A, um
float32 solve_time_ms            # optimizer wall time for this decision, ms
string optimizer                 # "grid", "dual_annealing", ...
string model_id                  # soft sensor checkpoint the plan was computed with
bool fallback                    # true: a safe default plan, not an optimized one
string detail                    # optimizer status, or the reason of a fallback

# Authentication (SECURITY.md): the controller signs every field above plus key_id and sequence
# with Ed25519; the press applies only commands that verify with a public key it trusts.
string key_id                    # signing key: first 8 bytes of SHA-256(public key), hex; "" unsigned
uint64 sequence                  # per key, increasing with every command (a replay repeats one)
uint8[] signature                # Ed25519 signature (64 bytes) of the canonical encoding; empty = none
