"""njf_data: the njf dataset format and every pipeline stage up to and including shards.

This package never imports ``njf_model``: dependencies point one way,
``njf_cli -> njf_model -> njf_data``.
"""

__version__ = "0.1.0"
