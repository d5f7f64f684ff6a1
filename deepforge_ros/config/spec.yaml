# The part specification the controller enforces and the plant is judged by: the single source
# of field A, the grain-size limit and the safety margin (read by deepforge_ros.spec).
# Rows are z nodes from the lower die (0) to the top (20), columns r nodes from the axis (0) to
# the outer surface (10), both inclusive. See docs/calibration.md for why this block.
field_a:
  rows: [1, 19]
  cols: [0, 10]
grain_size_limit_um: 35.0     # the final mean austenite grain size must stay at or below this
safety_margin_um: 2.0         # fixed-margin mode only (risk none): plans held to limit - margin;
                              # with a risk the margin comes from the run-to-run correction
wait_cost_weight: 0.3         # k of J = violations + k * sum(normalized waits)
