# The training recipe behind njf's most accurate poppy-arm runs (docs/benchmarks.md,
# "Three quarters of the samples rendered into the input view", "The wide box for rays
# at a third seed" for its box, and "The hour filled" for its steps):
#
#   njf train DATASET --out RUN --config examples/train-poppy-accuracy.yaml --seed 4
#
# It turns the input view's domain randomisation off, so a run trained with it is meant
# for the scene its capture was recorded in: before another table colour its loops
# stall, where runs trained with randomisation hold (docs/control-history.md).
steps: 11000                # the cosine schedule spans them; 50-53 minutes on the fifty-fourth session's
                            # two-core VM, where 8000 took 39 and held-out depth was 0.5-0.6 mm worse
                            # ("The hour filled"). On a VM where 8000 steps take over 43 minutes, pass
                            # --set steps=8000 to stay within the hour
background_probability: 0   # no procedural background behind the robot mask
patch_probability: 0        # no patches laid over the robot
input_view_fraction: 0.75   # three quarters of the rendered samples in the view the encoder sees
sample_box_quantile: 0.001  # rays sampled in a box wide enough for the hand's reach; the crop keeps the
                            # tight box (held-out depth lower at seeds 3, 4 and 5: "The wide box for rays")
threads: 2
