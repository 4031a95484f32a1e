"""The bottom layer: the data model (records, primitive sets), provenance, registries, progress, strict JSON and
number validation, staged output folders. Imports nothing else of ours."""
