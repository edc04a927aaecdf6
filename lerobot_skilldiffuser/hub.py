"""The model card pushed with a SkillDiffuser checkpoint.

lerobot's own card calls `ModelCard.validate()`, which asks the Hub even offline; this card is
rendered locally from `templates/skilldiffuser_model_card.md` and needs no network.
"""

import logging
import shlex
import sys
from importlib.resources import files
from pathlib import Path

from huggingface_hub import ModelCard, ModelCardData
from lerobot.policies.pretrained import _build_card_context

from .eval_results import load_success_rows
from .skill_statistics import USED_SKILL_MIN_SHARE, usage_from_counts

# Where the card looks for evaluation results: `lerobot-eval --output_dir=<train output_dir>/eval`.
EVAL_INFO_RELATIVE_PATH = Path("eval") / "eval_info.json"
MODEL_CARD_TEMPLATE = "skilldiffuser_model_card.md"

logger = logging.getLogger(__name__)


def training_command() -> str:
    """The command line of the running process, with the console script's name."""
    return shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]])


def codebook_summary(shares: list[float]) -> dict:
    """Shares of assignments per skill -> perplexity and number of used skills."""
    usage = usage_from_counts(shares)
    return {
        "shares": shares,
        "perplexity": usage.perplexity,
        "codes_used": usage.codes_used,
        "min_share_percent": 100 * USED_SKILL_MIN_SHARE,
    }


def build_model_card(policy, cfg=None, dataset_meta=None) -> ModelCard:
    """Render the card of `policy` (a SkillDiffuserPolicy) for its `config.repo_id`.

    Args:
        cfg: lerobot's TrainPipelineConfig when called at the end of training.
        dataset_meta: the training dataset's LeRobotDatasetMetadata.
    """
    config = policy.config
    dataset_repo_id = cfg.dataset.repo_id if cfg is not None else None
    card_data = ModelCardData(
        license=config.license or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=sorted(set(config.tags or []) | {"robotics", "lerobot", config.type}),
        model_name=config.type,
        datasets=dataset_repo_id,
    )
    context = _build_card_context(cfg, dataset_meta, config.input_features, config.output_features)
    eval_info = Path(cfg.output_dir) / EVAL_INFO_RELATIVE_PATH if cfg is not None and cfg.output_dir else None
    eval_results = None
    if eval_info is not None and eval_info.is_file():
        try:
            eval_results = {"source": EVAL_INFO_RELATIVE_PATH.as_posix(), "rows": load_success_rows(eval_info)}
        except ValueError as err:  # as lerobot's card promises: a bad results file never breaks a push
            logger.warning("The model card has no results: %s", err)
    template = files("lerobot_skilldiffuser").joinpath("templates", MODEL_CARD_TEMPLATE).read_text(encoding="utf-8")
    return ModelCard.from_template(
        card_data,
        template_str=template,
        **context,
        repo_id=config.repo_id,
        dataset_repo_id=dataset_repo_id,
        num_skills=config.num_skills,
        horizon=config.horizon,
        text_encoder=config.text_encoder_name,
        training_command=training_command(),
        codebook=codebook_summary(policy.model.codebook.assignment_shares()),
        eval_results=eval_results,
    )
