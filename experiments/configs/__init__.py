"""ml_collections experiment configs: `--config=experiments/configs/<name>.py`."""
