"""Demonstration files for training: the schema, writer and reader are the client's torch-free
:mod:`atlasvla_client.envs.demonstrations` (its docstring documents the files), re-exported here under the names
training code has always used. Imports numpy and h5py only (no torch).
"""

from __future__ import annotations

import h5py  # noqa: F401  the training commands read these files: without h5py they stop at start, saying which extra

from atlasvla_client.contract import ACTION_NAMES
from atlasvla_client.contract import EPISODE_FORMAT as FORMAT
from atlasvla_client.contract import EPISODE_SCHEMA_VERSION as SCHEMA_VERSION
from atlasvla_client.envs.demonstrations import (
    ALL_FIELDS,
    INDEX_NAME,
    SOURCE_DAGGER,
    DatasetError,
    RecordedEpisode,
    episode_path,
    is_complete,
    list_episodes,
    load_index,
    read_episode,
    read_episode_attrs,
    trainable,
    write_episode,
    write_index,
)

__all__ = [
    "SCHEMA_VERSION",
    "FORMAT",
    "ACTION_NAMES",
    "ALL_FIELDS",
    "DatasetError",
    "RecordedEpisode",
    "write_episode",
    "read_episode",
    "read_episode_attrs",
    "is_complete",
    "list_episodes",
    "trainable",
    "SOURCE_DAGGER",
    "episode_path",
    "write_index",
    "load_index",
    "INDEX_NAME",
]
