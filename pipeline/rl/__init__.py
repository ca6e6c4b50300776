"""Seed 000's residual policy: a branching dueling double DQN that adds gated torque corrections to the
delay-shifted inverse-dynamics feedforward, the Smith predictor it is compared with, the delay estimator's
adapter, training and the seeded evaluation of every controller."""
