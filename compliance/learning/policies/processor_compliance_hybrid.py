"""Processors of "compliance_hybrid" (shared with the other compliance policies)."""

from __future__ import annotations

from .processor_compliance_smolvla import make_compliance_pre_post_processors


def make_compliance_hybrid_pre_post_processors(config, dataset_stats=None):
    return make_compliance_pre_post_processors(config, dataset_stats)
