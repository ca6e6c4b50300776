# params.kinematic.yaml's two kinematic models alone (forward_fk, inverse_ik), for reports/bench/fit_kinematic.json:
# flexid fit --params params.kinematic-only.yaml --aligned datasets/flexarm-aligned --unaligned datasets/flexarm \
#   --models /tmp/kin/models --metrics /tmp/kin/fit_kinematic.json --plots /tmp/kin/plots
overlay_of: params.yaml
fit:
  models:
  - name: forward_fk
    inputs:
    - feature: action
    outputs:
    - feature: observation.tip_position
    input_taps:
    - 0
    - 5
    - 10
    - 20
    - 40
    raw_inputs: false
    derived:
    - name: fk
      op: forward_kinematics
      of:
      - action
  - name: inverse_ik
    inputs:
    - feature: observation.tip_position
    outputs:
    - feature: action
    input_taps:
    - 0
    - 5
    - 10
    - 20
    - 40
    raw_inputs: false
    derived:
    - name: ik
      op: inverse_kinematics
      of:
      - observation.tip_position
