# The training recipe behind njf's most accurate poppy-arm runs (docs/benchmarks.md,
# "Three quarters of the samples rendered into the input view", and "The wide box for rays
# at a third seed" for its box):
#
#   njf train DATASET --out RUN --config examples/train-poppy-accuracy.yaml --seed 4
#
# It turns the input view's domain randomisation off, so a run trained with it is meant
# for the scene its capture was recorded in: before another table colour its loops
# stall, where runs trained with randomisation hold (docs/control-history.md).
steps: 8000                 # the cosine schedule spans them; about 35-65 minutes on two cores (the VM varies)
background_probability: 0   # no procedural background behind the robot mask
patch_probability: 0        # no patches laid over the robot
input_view_fraction: 0.75   # three quarters of the rendered samples in the view the encoder sees
sample_box_quantile: 0.001  # rays sampled in a box wide enough for the hand's reach; the crop keeps the
                            # tight box (held-out depth lower at seeds 3, 4 and 5: "The wide box for rays")
threads: 2
