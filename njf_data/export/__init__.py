"""Exports of a dataset to other tools' conventions (nerfstudio, PLY point clouds).

Conversions happen here, at the edge (docs/conventions.md); nothing in njf reads an export.
"""
