# Grain sizes measured on one finished part (metallography of a sample part, hours after it was
# forged), published on quality/part_measurements by the lab (`deepforge measure FILE.csv`, or
# the simulated lab of plant_node). The controller compares them with the soft sensor's final
# prediction of the same part and learns its press's bias from them (GrainCorrection).
# Position i is the node (rows[i], cols[i]) of the 21 x 11 grid of MicrostructureField:
# row = z from the lower die (0) to the top (20), col = r from the axis (0) to the outer
# surface (10). Only the positions in field A count for the correction.

std_msgs/Header header           # stamp: when the measurement was sent; frame_id: the lab
string workpiece_id              # the part, as the press named it in its events
string press_id                  # the press it was forged on; empty: the receiving press
string method                    # how it was measured, e.g. "ASTM E112 linear intercept"
int64 measured_at_ns             # when the lab measured it, Unix time in ns; 0 = unknown
uint8[] rows                     # node row of each measured position, 0..20
uint8[] cols                     # node column of each measured position, 0..10
float64[] grain_size_um          # measured mean austenite grain size at each position, um

# Authentication (SECURITY.md, "Signed measurements"): the lab signs every field above except the
# header with its Ed25519 key; a controller given measurement_public_keys applies only
# measurements that verify with one of them.
string key_id                    # signing key: first 8 bytes of SHA-256(public key), hex; "" unsigned
uint8[] signature                # Ed25519 signature (64 bytes) of the canonical encoding; empty = none
