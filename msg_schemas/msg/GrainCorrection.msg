# The controller's run-to-run correction of one press, learned from measured parts
# (PartMeasurement): the bias of the soft sensor's final largest grain size in field A on this
# press and the margin below the limit the controller plans with. Published by mpc_node on
# deepforge/grain_correction at start (the state it loaded, or the prior) and after every
# change (a part's prediction recorded, a measurement applied), reliable and transient local.

std_msgs/Header header           # stamp: the controller's clock when the correction changed
string press_id                  # the press the correction belongs to
# The residual of a part is linear in its last wait w (wt_3, between the last stroke and the
# quench): bias_um + slope_um * (w - W_REF) / W_SCALE, with W_REF and W_SCALE of
# deepforge_ros/control/correction.py; bias, spread and margin are those of a part whose last
# wait is W_REF (the margin of a plan depends on its last wait).
float64 bias_um                  # learned bias: measured - predicted largest grain size in A, um
float64 slope_um                 # change of the bias per W_SCALE more last wait, um
float64 spread_um                # predictive spread of the next part's residual, um
float64 risk                     # the controller's risk of a part above the limit; 0 = fixed margin
float64 margin_um                # margin below the limit planned with at that risk, um
uint32 measurements              # measured parts behind the correction
string last_workpiece_id         # the part of the latest applied measurement; empty: none yet
float64 last_residual_um         # its residual (measured - predicted max in A), um; NaN = none
string detail                    # one line: what changed, the state file, any problem saving it
