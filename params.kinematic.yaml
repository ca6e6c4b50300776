# An example of derived regressors (pipeline/nn/features.py) on the simulated rig: beside the default
# forward and inverse models (raw taps), the same models on the rig's rigid kinematics of their inputs.
# `flexid fit --params params.kinematic.yaml ...` (or `dvc exp run` with these fit.models). The geometry of a
# kinematic feature is the `rig` section's unless the feature gives its own `rig`.
#
# Least-squares FIR on the same rows and leave-one-episode-out folds 0-4 of datasets/flexarm-aligned
# (tests/test_regressors.py shows the forward case on the smoke rig):
#   forward: raw joint angles 10.66 mm, FK(command) 3.76 mm;  inverse: raw tip 20.0 mrad, IK(tip) 1.12 mrad.
overlay_of: params.yaml

fit:
  models:
    - name: forward            # commanded joint angles -> tracked tip (m)
      inputs: [{feature: action}]
      outputs: [{feature: observation.tip_position}]
      input_taps: [0, 5, 10, 20, 40]
    - name: inverse            # desired tip -> joint commands (rad)
      inputs: [{feature: observation.tip_position}]
      outputs: [{feature: action}]
      input_taps: [0, 5, 10, 20, 40]
    - name: forward_fk         # the tip from the rigid forward kinematics of the tapped commands
      inputs: [{feature: action}]
      outputs: [{feature: observation.tip_position}]
      input_taps: [0, 5, 10, 20, 40]
      raw_inputs: false        # FK(command) alone: its trivial baseline is the rigid FK itself
      derived:
        - {name: fk, op: forward_kinematics, of: [action]}
    - name: inverse_ik         # the commands from the rigid inverse kinematics of the tapped tip
      inputs: [{feature: observation.tip_position}]
      outputs: [{feature: action}]
      input_taps: [0, 5, 10, 20, 40]
      raw_inputs: false
      derived:
        - {name: ik, op: inverse_kinematics, of: [observation.tip_position]}
