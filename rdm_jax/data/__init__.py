"""Datasets: D4RL-layout HDF5 files, normalizers and diffusion training windows."""

from rdm_jax.data.d4rl import DatasetMismatchError, load_d4rl, write_d4rl
from rdm_jax.data.normalizers import (
    NORMALIZERS,
    CDFNormalizer,
    GaussianNormalizer,
    LimitsNormalizer,
    Normalizer,
    fit_normalizer,
    normalizer_from_dict,
)
from rdm_jax.data.sequence import (
    Batch,
    SequenceConfig,
    SequenceDataset,
    discounted_returns_to_go,
    make_sequence_dataset,
    sample_batch,
)
from rdm_jax.data.transitions import (
    InvalidDatasetError,
    TransitionData,
    episode_bounds,
    validate_arrays,
)

__all__ = [
    "NORMALIZERS",
    "Batch",
    "CDFNormalizer",
    "DatasetMismatchError",
    "GaussianNormalizer",
    "InvalidDatasetError",
    "LimitsNormalizer",
    "Normalizer",
    "SequenceConfig",
    "SequenceDataset",
    "TransitionData",
    "discounted_returns_to_go",
    "episode_bounds",
    "fit_normalizer",
    "load_d4rl",
    "make_sequence_dataset",
    "normalizer_from_dict",
    "sample_batch",
    "validate_arrays",
    "write_d4rl",
]
