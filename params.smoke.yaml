# Small parameters for the end-to-end test (tests/test_pipeline_e2e.py) and the benches: seconds, not
# minutes. Only the values that differ from params.yaml are here; the loader puts them over it (mappings
# merge key by key, lists of mappings item by item), so the two cannot drift apart.
overlay_of: params.yaml

rig:
  links:
    - elements: 2
    - elements: 2

simulate:
  step_s: 0.004
  sensors:
    strain_rate_hz: 250
  circle:
    period_s: 3.0
    revolutions: 1
  excitation:
    count: 1
    duration_s: 4.0

fit:
  lm:
    epochs: 40
  seed_network_epochs: 3

teleop:
  tasks: [hold, contour]
  regimes: [constant, burst]
  duration_s: 2.0

fit_delay:
  epochs: 2
