"""JSON Schemas (draft 2020-12) for every JSON file of the njf dataset format.

This folder is installed as the package ``njf_schemas`` so the schemas travel with njf;
load them with :func:`njf_data.jsonio.load_schema`.
"""
