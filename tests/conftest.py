"""Fixtures several test modules share."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture(scope="module")
def tiny_cache(tmp_path_factory):
    """A training cache of two 3 s synthetic recordings (day, night): 1 s sequences, 0.7 s of
    each to training, no balancing."""
    from gefu_sim.data.cache import build_cache
    from gefu_sim.data.protocol import ProtocolConfig
    from test_data import synthetic_recording

    d = tmp_path_factory.mktemp("cache")
    for k in range(2):
        synthetic_recording(d / f"r{k}.hdf5", seconds=3.0, seed=k, condition=["day", "night"][k])
    build_cache([d], d / "cache.h5", ProtocolConfig(sequence_s=1.0, train_s=0.7, keep_fraction=1.0), progress=False)
    return d / "cache.h5"
