"""Pre- and post-processing pipelines of the SkillDiffuser policy.

lerobot's default steps (rename, batch, device, normalize; unnormalize, cpu) with one step of
ours in front: a check that every sample carries a language instruction. Tokenization is not a
processor step: the policy tokenizes and caches the frozen text encoder's features per
instruction (see `text_encoder.py`).
"""

from dataclasses import dataclass
from typing import Any

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    EnvTransition,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    TransitionKey,
)
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

from .configuration_skilldiffuser import SkillDiffuserConfig
from .text_encoder import instruction_list

INSTRUCTION_CHECK_STEP = "skilldiffuser_instruction_check"


@ProcessorStepRegistry.register(name=INSTRUCTION_CHECK_STEP)
@dataclass
class InstructionCheckProcessorStep(ProcessorStep):
    """Fail early, with a clear message, when a sample has no language instruction (`task`)."""

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        complementary = transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        instruction_list(complementary.get("task"))
        return transition

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def make_skilldiffuser_pre_post_processors(
    config: SkillDiffuserConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Instruction check, rename, add batch dim, device, normalize; then unnormalize and cpu."""
    steps = make_default_policy_processor_steps(config, dataset_stats)
    return make_policy_processor_pipelines(
        input_steps=[
            InstructionCheckProcessorStep(),
            steps.rename_observations,
            steps.add_batch_dim,
            steps.to_device,
            steps.normalize,
        ],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )
