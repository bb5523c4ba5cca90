"""njf_model: the Neural Jacobian Field model, trained from ``njf_data`` shards.

The model stages (train, eval-depth-flow, control) build on this package; it reads
data only through ``njf_data``.
"""
