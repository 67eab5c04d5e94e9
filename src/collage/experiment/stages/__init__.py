"""The stage kinds of an experiment, one module per part of the pipeline.

  data       generate (Meta-World demos), data (the user's files)
  features   fit (encoders that learn from the prior), embed
  retrieval  segment, retrieve
  policy     reference (one reference policy per retrieved set), weigh, train
  evaluate   evaluate (rollouts)
  preview    preview (frames for the report)

Importing this package registers every kind in `collage.experiment.graph.STAGES`.
"""

from collage.experiment.stages import data, evaluate, features, policy, preview, retrieval
from collage.experiment.stages.common import (
    DATASET,
    EMBED_INFO,
    ENCODER_FILE,
    EVAL,
    MATCHES,
    OFFLINE,
    POLICY_DIR,
    PREVIEW,
    REFERENCE,
    RETRIEVED,
    SEGMENTS,
    SUMMARY,
    WEIGHTS,
    open_data,
    read_json,
)

__all__ = [
    "DATASET",
    "EMBED_INFO",
    "ENCODER_FILE",
    "EVAL",
    "MATCHES",
    "OFFLINE",
    "POLICY_DIR",
    "PREVIEW",
    "REFERENCE",
    "RETRIEVED",
    "SEGMENTS",
    "SUMMARY",
    "WEIGHTS",
    "data",
    "evaluate",
    "features",
    "open_data",
    "policy",
    "preview",
    "read_json",
    "retrieval",
]
