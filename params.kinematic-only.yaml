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
