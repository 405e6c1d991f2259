"""Experiment scripts (absl flags + ml_collections configs).

Pipeline (README):  make data → `train` → `evaluate` → `sweep` → `plot`; `demo` runs it all.
`from_config` turns a config into the library's objects (the glue the scripts share);
everything else lives in `rdm_jax`.
"""
