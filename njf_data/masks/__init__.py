"""Robot segmentation without human input: `njf segment` (see :mod:`njf_data.masks.segment`)."""
