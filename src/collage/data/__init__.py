"""Episodes and datasets: the shared model, readers for every supported layout, a writer.

`open_dataset(path)` picks the reader (robomimic/LIBERO HDF5, LeRobot v2.x/v3.0,
RLDS/TFDS); `write_robomimic(path, episodes)` writes the project's HDF5 layout.
"""

from collage.data.episode import (
    Camera,
    Dataset,
    Episode,
    LazyArray,
    Provenance,
    episode_fingerprint,
)
from collage.data.open import detect_format, open_dataset
from collage.data.options import ORIENTATIONS, ReaderOptions, reader_options_for
from collage.data.robomimic_writer import write_robomimic
from collage.data.summary import ee_pos_note

__all__ = [
    "ORIENTATIONS",
    "Camera",
    "Dataset",
    "Episode",
    "LazyArray",
    "Provenance",
    "ReaderOptions",
    "detect_format",
    "ee_pos_note",
    "episode_fingerprint",
    "open_dataset",
    "reader_options_for",
    "write_robomimic",
]
