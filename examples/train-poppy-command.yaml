# The accuracy recipe (examples/train-poppy-accuracy.yaml) with the command the input image was taken at
# given to the whole field: the surface Jacobian (model.command_input) and the density and colour
# (model.command_geometry). For a robot whose pose its command sets, as poppy's servos do; not for one
# whose pose a payload, contact or hysteresis moves, where the image must say where the robot is.
#
#   njf train DATASET --out RUN --config examples/train-poppy-command.yaml --seed 3
#
# On poppy's 300 x 2 capture, scored on twenty held-out samples of the 100 x 4 capture (docs/benchmarks.md,
# "The command in the geometry too"): depth 5.31 and 5.41 mm at seeds 3 and 5 (the accuracy recipe:
# 5.90 and 6.11 at 11,000 steps), flow 0.29 px (0.37); seed 3 took 46 minutes on the two-core AMD VM.
# A run trained with it needs the command at every encode: evaluation passes the shards', control the
# one it last sent. It is for geometry, not for the control loop: with poppy's tasks its square ended
# 18.2 and 13.3 mm off over twelve loops at those seeds, against 8.68 and 1.05 for the same runs with the
# command in the Jacobian alone (MIT level, 1.20 and 1.36 mm; docs/control-history.md, fifty-ninth session).
steps: 10000                # what was measured; the accuracy recipe's 11,000 were not tried with the command
background_probability: 0   # no procedural background behind the robot mask
patch_probability: 0        # no patches laid over the robot
input_view_fraction: 0.75   # three quarters of the rendered samples in the view the encoder sees
sample_box_quantile: 0.001  # rays sampled in a box wide enough for the hand's reach
threads: 2
model:
  command_input: true       # the surface Jacobian sees the command
  command_geometry: true    # the density and colour see it too
