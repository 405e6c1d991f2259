"""Experiment scripts (absl flags + ml_collections configs).

Pipeline (README):  make data → `train` → `evaluate` → `sweep` → `plot`; `demo` runs it all.
`from_config` turns a config into the library's objects, `results_folder` places and
describes results (the glue the scripts share); everything else lives in `rdm_jax`.
`evaluate` and `sweep` are one program (`evaluate.run`) over two grids.
"""
