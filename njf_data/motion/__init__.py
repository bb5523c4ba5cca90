"""Motion from the capture: dense optical flow t -> t+1 and long-term point tracks.

``flow``: the flow backends (OpenCV DIS by default, Farneback, torchvision RAFT with local
weights, and the sim's ground truth as an explicit oracle). ``tracking``: point tracks by
chaining the flow (default) or flow-initialised Lucas-Kanade with forward-backward checks.
``storage``: the files of ``flow/``, ``tracks/`` and ``masks/`` (docs/format.md).
``stages`` and ``track_stage``: `njf extract-flow` and `njf track`. ``evaluate``:
`njf eval-motion`, everything scored against the sim's ground truth.
"""
