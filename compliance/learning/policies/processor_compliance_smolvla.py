"""Pre/post-processors of the compliance policies (lerobot processor pipeline, SmolVLA tokenisation).

Normalisation covers the images (identity), ``observation.state`` and ``action`` (MEAN_STD with the
given statistics). ``observation.force_history`` passes through raw (the policy standardises it
after its newton-scale bias injection) and ``action.log_k_mask`` is not an observation, so the
training loop carries it around the pipeline.
"""

from __future__ import annotations

from typing import Any

import torch

from lerobot.configs import FeatureType
from lerobot.processor import (
    AddBatchDimensionProcessorStep,
    DeviceProcessorStep,
    NewLineTaskProcessorStep,
    NormalizerProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    RenameObservationsProcessorStep,
    TokenizerProcessorStep,
    UnnormalizerProcessorStep,
    make_policy_processor_pipelines,
)
from lerobot.utils.constants import ACTION

from .configuration_compliance_smolvla import ComplianceSmolVLAConfig

FORCE_KEY = "observation.force_history"


def make_compliance_pre_post_processors(
    config: ComplianceSmolVLAConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    norm_features = {
        k: f
        for k, f in {**config.input_features, **config.output_features}.items()
        if k != FORCE_KEY and (f.type is not FeatureType.ACTION or k == ACTION)
    }
    action_features = {ACTION: config.output_features[ACTION]}
    input_steps = [
        RenameObservationsProcessorStep(rename_map={}),
        AddBatchDimensionProcessorStep(),
        NewLineTaskProcessorStep(),
        TokenizerProcessorStep(
            tokenizer_name=config.vlm_model_name,
            padding=config.pad_language_to,
            padding_side="right",
            max_length=config.tokenizer_max_length,
        ),
        DeviceProcessorStep(device=config.device),
        NormalizerProcessorStep(
            features=norm_features, norm_map=config.normalization_mapping, stats=dataset_stats
        ),
    ]
    output_steps = [
        UnnormalizerProcessorStep(
            features=action_features, norm_map=config.normalization_mapping, stats=dataset_stats
        ),
        DeviceProcessorStep(device="cpu"),
    ]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=output_steps)


def make_compliance_smolvla_pre_post_processors(config, dataset_stats=None):
    return make_compliance_pre_post_processors(config, dataset_stats)
