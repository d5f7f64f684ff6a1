# The six 21 x 11 fields of the workpiece state y_k (end of wait k), predicted by the DeepForge
# soft sensor (deepforge/fields) or the plant's ground truth (plant/ground_truth/fields).
# data is row-major (channel, row, col): row = z from the lower die (0) to the top (20),
# col = r from the axis (0) to the outer surface (10). Nodes are material points of the initial
# 20 x 10 element mesh, so displacements are from the initial position.

uint8 N_ROWS = 21                    # nodes along z
uint8 N_COLS = 11                    # nodes along r
uint8 N_CHANNELS = 6                 # fields per node
# Channel indices and names (unit in the name):
uint8 TEMPERATURE_C = 0              # temperature, C
uint8 UX_MM = 1                      # radial displacement, mm
uint8 UY_MM = 2                      # axial displacement, mm
uint8 EQPLAST = 3                    # cumulative equivalent plastic strain, -
uint8 RECRYSTALLIZED_FRACTION = 4    # recrystallized fraction, - (0-1)
uint8 GRAIN_SIZE_UM = 5              # mean austenite grain size, um
# The channel names in index order, comma-separated:
string CHANNEL_NAMES = "temperature_c,ux_mm,uy_mm,eqplast,recrystallized_fraction,grain_size_um"

uint8 SOURCE_SOFT_SENSOR = 0         # predicted by the DeepForge network
uint8 SOURCE_GROUND_TRUTH = 1        # computed by the FE plant (simulation only)

std_msgs/Header header           # stamp: stamp of the input (IR frame / event) it was computed from
string workpiece_id              # billet the state belongs to
uint8 stroke_index               # k of y_k (1..3)
uint8 source                     # SOURCE_*
string model_id                  # soft sensor checkpoint id; "fe-plant" for ground truth
uint8 rows                       # N_ROWS
uint8 cols                       # N_COLS
float32[] data                   # N_CHANNELS * rows * cols values, (channel, row, col) row-major
float32 inference_time_ms        # time the soft sensor needed for this prediction, ms (0 for truth)
# What the soft sensor knows about its own error (soft sensor with uncertainty heads only;
# otherwise coverage 0, half_width empty, the rest NaN / false):
float32 coverage                 # probability the bounds below hold (e.g. 0.9), 0 = no bounds
float32[] half_width             # same layout as data: data +- half_width covers each value
float32 grain_size_a_upper_um    # upper bound of the largest grain size in field A, um
float32 contour_consistency      # mismatch of the newest contour s_(k-1) with its prediction
float32 consistency_threshold    # the alarm threshold of that statistic
bool mismatch_alarm              # a check of this part was above its threshold: the press does not behave as the trained ones
