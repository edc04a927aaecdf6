"""`skilldiffuser-skills`: what the skills of a SkillDiffuser checkpoint mean, in one command.

Runs the skill predictor over a dataset at a rollout's planning points and writes, in
`--output_dir`: `skills.json` (skill sequences, codebook usage, skill x word counts, top words,
skill-instruction mutual information, where in the episodes each skill is chosen),
`skill_word_heatmap.png`, `wordcloud_skill_<k>.png` per used skill, `codebook_usage.png` and
`skill_phases.png`. With `--env.type`, it also rolls out each requested skill, forced,
from a few reset states and saves `rollout_skill_<k>.png`.

Examples:

```shell
skilldiffuser-skills --policy.path=outputs/skilldiffuser/checkpoints/005000/pretrained_model \
    --dataset.repo_id=me/lorel_sawyer --dataset.root=datasets/lorel_sawyer --output_dir=outputs/skills
skilldiffuser-skills --policy.path=me/skilldiffuser_mt10 --dataset.repo_id=me/mt10 --max_episodes=200 \
    --output_dir=outputs/skills_mt10 --env.type=metaworld --env.task=drawer-open-v3 --rollout_skills=0,4,11
skilldiffuser-skills --help
```

Options are draccus-style `--key=value`, as in lerobot's CLIs; `--policy.*` overrides the
checkpoint's config. User errors print one line and exit with status 2; Ctrl-C exits with 130 and
leaves `--output_dir` as it was.
"""

import json
import logging
import shutil
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

from draccus.utils import ParsingError
from lerobot.configs import parser
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import EnvConfig
from lerobot.policies.factory import make_pre_post_processors
from lerobot.processor.pipeline import ProcessorMigrationError
from lerobot.utils.import_utils import register_third_party_plugins
from safetensors import SafetensorError

from ..console_logging import console_logging
from ..load_errors import STATE_DICT_MISMATCH_SIGNS, load_failure, one_line
from ..modeling_skilldiffuser import SkillDiffuserPolicy
from ..skill_statistics import (
    DEFAULT_STOP_WORDS,
    CodebookUsage,
    SkillPhase,
    SkillPurity,
    SkillWordCounts,
    codebook_usage,
    skill_instruction_purity,
    skill_phases,
    skill_word_counts,
    top_words,
)
from . import plots
from .dataset_skills import EpisodeSkills, open_planning_dataset, predict_dataset_skills
from .errors import SkillsToolError
from .rollouts import ForcedSkillEpisode, forced_skill_rollouts

PROG = "skilldiffuser-skills"
EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT, what shells report for Ctrl-C
POLICY_TYPE = SkillDiffuserPolicy.name
REPORT_FILE = "skills.json"
HEATMAP_FILE = "skill_word_heatmap.png"
CODEBOOK_USAGE_FILE = "codebook_usage.png"
SKILL_PHASES_FILE = "skill_phases.png"
WORDCLOUD_FILE = "wordcloud_skill_{skill}.png"
ROLLOUT_FILE = "rollout_skill_{skill}.png"
ALL_SKILLS = "all"

logger = logging.getLogger(__name__)


@dataclass
class SkillsDatasetConfig:
    # Repo id of the LeRobotDataset (its name when it is read from --dataset.root).
    repo_id: str
    # Local directory of the dataset; None reads it from the Hugging Face cache or the Hub.
    root: str | None = None
    # Hub revision (tag, branch or commit) of the dataset.
    revision: str | None = None
    # Video decoding backend ("torchcodec" or "pyav"); None lets lerobot choose.
    video_backend: str | None = None


@dataclass
class SkillsToolConfig:
    # Where the outputs go. It must not exist (or be empty), unless --overwrite=true and it holds an
    # earlier run's skills.json; the outputs are written beside it and moved into place at the end.
    output_dir: Path
    dataset: SkillsDatasetConfig
    # The checkpoint: --policy.path=DIR_OR_REPO, plus optional --policy.* overrides of its config.
    policy: PreTrainedConfig | None = None
    # An env for forced-skill rollouts (--env.type=metaworld --env.task=...); None: no rollouts.
    env: EnvConfig | None = None
    # Only the first N episodes of the dataset; None: every episode.
    max_episodes: int | None = None
    # Planning points per forward pass of the skill predictor.
    batch_size: int = 64
    # DataLoader workers that load and decode the dataset frames (0: in the main process).
    num_workers: int = 4
    # Words left out of the word statistics (compared in lowercase).
    stop_words: list[str] = field(default_factory=lambda: list(DEFAULT_STOP_WORDS))
    # Words listed per skill in skills.json, most frequent first.
    top_words: int = 10
    # Rows of the heat map: the most frequent words; None shows every word.
    heatmap_max_words: int | None = None
    # Word cloud size in pixels.
    wordcloud_width: int = 400
    wordcloud_height: int = 300
    # Skills to roll out: "all" (every skill used on the dataset) or a comma list such as "0,4,11".
    rollout_skills: str = ALL_SKILLS
    # Reset states per env task (seeds seed, seed + 1, ...), the same ones for every skill.
    rollout_resets: int = 3
    # Plans per rollout, each of the policy's replan_every steps and all with the forced skill;
    # None: the whole episode.
    rollout_plans: int | None = 1
    # Frames per rollout in rollout_skill_<k>.png, evenly spaced from the reset to the last step.
    rollout_strip_frames: int = 8
    # Step-info keys reported as detectors; None: every key ending in "success".
    rollout_detectors: list[str] | None = None
    # Seed of the env resets, the planning noise and the word-cloud layouts.
    seed: int = 1000
    # Replace an --output_dir that holds an earlier run's outputs.
    overwrite: bool = False

    def __post_init__(self):
        # As lerobot-eval does: the policy config comes from --policy.path, with --policy.* overrides.
        policy_path = parser.get_path_arg("policy")
        if policy_path:
            try:
                self.policy = PreTrainedConfig.from_pretrained(
                    policy_path, cli_overrides=parser.get_cli_overrides("policy") or []
                )
            except (OSError, ValueError) as err:
                if Path(policy_path).exists():
                    problem = "not a policy checkpoint"
                else:
                    problem = load_failure(err) or "no such directory, and no Hub model repo of that name"
                raise SkillsToolError(f"--policy.path={policy_path}: {problem}: {one_line(err)}") from err
            self.policy.pretrained_path = Path(policy_path)
        positive = {
            "batch_size": self.batch_size,
            "top_words": self.top_words,
            "rollout_resets": self.rollout_resets,
            "rollout_strip_frames": self.rollout_strip_frames,
            "max_episodes": self.max_episodes,
            "heatmap_max_words": self.heatmap_max_words,
            "rollout_plans": self.rollout_plans,
        }
        for name, value in positive.items():
            if value is not None and value < 1:
                raise SkillsToolError(f"--{name} must be at least 1, got {value}")
        parse_skill_list(self.rollout_skills)

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        """Lets lerobot's parser take `--policy.path=DIR_OR_REPO`."""
        return ["policy"]


def parse_skill_list(spec: str) -> list[int] | None:
    """"all" -> None; "0,4,11" -> [0, 4, 11]."""
    if spec == ALL_SKILLS:
        return None
    try:
        return [int(part) for part in spec.split(",")]
    except ValueError:
        raise SkillsToolError(
            f"--rollout_skills={spec}: expected '{ALL_SKILLS}' or skill indices such as 0,4,11"
        ) from None


def run(cfg: SkillsToolConfig) -> dict:
    """Compute the statistics, plots and rollouts of `cfg` into `cfg.output_dir`; return skills.json."""
    if cfg.policy is None or cfg.policy.pretrained_path is None:
        raise SkillsToolError("--policy.path=DIR_OR_REPO is required")
    if cfg.policy.type != POLICY_TYPE:
        raise SkillsToolError(
            f"--policy.path={cfg.policy.pretrained_path} is a '{cfg.policy.type}' policy, not '{POLICY_TYPE}'"
        )
    check_output_dir(cfg.output_dir, cfg.overwrite)
    num_skills = cfg.policy.num_skills
    requested = parse_skill_list(cfg.rollout_skills)
    outside = [skill for skill in requested or [] if not 0 <= skill < num_skills]
    if outside:
        raise SkillsToolError(f"--rollout_skills: {outside} are not in the codebook (0 to {num_skills - 1})")

    path = str(cfg.policy.pretrained_path)
    device_override = {"device_processor": {"device": cfg.policy.device}}
    try:
        policy = SkillDiffuserPolicy.from_pretrained(path, config=cfg.policy)
        preprocessor, postprocessor = make_pre_post_processors(
            cfg.policy, pretrained_path=path, preprocessor_overrides=device_override
        )
    except (OSError, SafetensorError) as err:  # missing or broken weights or processors, or no access
        problem = load_failure(err) or "incomplete checkpoint"
        raise SkillsToolError(f"--policy.path={path}: {problem}: {one_line(err)}") from err
    except ProcessorMigrationError as err:  # lerobot's answer to missing processor files
        raise SkillsToolError(f"--policy.path={path}: incomplete checkpoint: {err.original_error}") from err
    except RuntimeError as err:
        if not any(sign in str(err) for sign in STATE_DICT_MISMATCH_SIGNS):
            raise
        raise SkillsToolError(
            f"--policy.path={path}: the weights do not match config.json: {one_line(err)}"
        ) from err
    dataset = open_planning_dataset(
        cfg.dataset.repo_id,
        cfg.dataset.root,
        cfg.policy.n_obs_steps,
        cfg.max_episodes,
        cfg.dataset.revision,
        cfg.dataset.video_backend,
    )
    logger.info("Predicting skills at the planning points of %d episodes", dataset.num_episodes)
    episodes = predict_dataset_skills(policy, preprocessor, dataset, cfg.batch_size, cfg.num_workers)
    statistics = dataset_statistics(episodes, num_skills, cfg.stop_words)
    report = skill_report(cfg, statistics)

    rollouts = None
    if cfg.env is not None:
        skills = requested if requested is not None else statistics.usage.used_skills
        logger.info("Rolling out skills %s in %s", skills, cfg.env.type)
        rollouts = forced_skill_rollouts(
            policy,
            preprocessor,
            postprocessor,
            cfg.env,
            skills,
            cfg.rollout_resets,
            cfg.rollout_plans,
            cfg.rollout_strip_frames,
            cfg.seed,
            cfg.rollout_detectors,
        )
        report["rollouts"] = rollout_report(cfg, policy.config.replan_every, rollouts)

    with staged_output_dir(cfg.output_dir) as staging:
        _write_outputs(cfg, staging, statistics, report, rollouts)
    logger.info("Wrote %s", cfg.output_dir)
    return report


@dataclass
class DatasetSkillStatistics:
    """Everything the dataset pass yields: the skill sequences and their statistics."""

    episodes: list[EpisodeSkills]
    usage: CodebookUsage
    word_counts: SkillWordCounts
    purity: SkillPurity
    phases: list[SkillPhase]


def dataset_statistics(
    episodes: list[EpisodeSkills], num_skills: int, stop_words: list[str]
) -> DatasetSkillStatistics:
    """Codebook usage, skill x word counts, skill-instruction information and the skills' places in
    their episodes over all planning points."""
    skills = [skill for episode in episodes for skill in episode.skills]
    instructions = [episode.task for episode in episodes for _ in episode.skills]
    return DatasetSkillStatistics(
        episodes=episodes,
        usage=codebook_usage(skills, num_skills),
        word_counts=skill_word_counts(skills, instructions, num_skills, stop_words),
        purity=skill_instruction_purity(skills, instructions),
        phases=skill_phases([(episode.task, episode.skills) for episode in episodes]),
    )


def skill_report(cfg: SkillsToolConfig, statistics: DatasetSkillStatistics) -> dict:
    """The dataset part of skills.json."""
    word_counts = statistics.word_counts
    return {
        "policy_path": str(cfg.policy.pretrained_path),
        "dataset": asdict(cfg.dataset),
        "num_skills": cfg.policy.num_skills,
        "replan_every": cfg.policy.replan_every,
        "n_obs_steps": cfg.policy.n_obs_steps,
        "num_episodes": len(statistics.episodes),
        "num_planning_points": sum(statistics.usage.counts),
        "episodes": [asdict(episode) for episode in statistics.episodes],
        "codebook_usage": asdict(statistics.usage),
        "skill_word_matrix": {
            "skills": list(range(cfg.policy.num_skills)),
            "words": word_counts.words,
            "counts": word_counts.counts.tolist(),  # (num_skills, num_words)
        },
        "top_words": [
            {"skill": skill, "words": [asdict(word) for word in top_words(word_counts, skill, cfg.top_words)]}
            for skill in statistics.usage.used_skills
        ],
        "skill_instruction_purity": asdict(statistics.purity),
        "skill_phases": [asdict(phase) for phase in statistics.phases],
        "stop_words": list(cfg.stop_words),
    }


def rollout_report(
    cfg: SkillsToolConfig, replan_every: int, rollouts: dict[int, list[ForcedSkillEpisode]]
) -> dict:
    """The rollout part of skills.json: per skill, its episodes and how often each detector fired."""
    return {
        "env_type": cfg.env.type,
        "env_task": cfg.env.task,
        "resets": cfg.rollout_resets,
        "plans": cfg.rollout_plans,
        "steps_per_plan": replan_every,
        "seed": cfg.seed,
        "skills": [
            {
                "skill": skill,
                "image": ROLLOUT_FILE.format(skill=skill),
                "detector_rates": _detector_rates(episodes),
                "episodes": [
                    {key: value for key, value in asdict(episode).items() if key != "frames"}
                    for episode in episodes
                ],
            }
            for skill, episodes in rollouts.items()
        ],
    }


def _detector_rates(episodes: list[ForcedSkillEpisode]) -> dict[str, float]:
    """Share of the episodes reporting each detector in which it fired."""
    detectors = sorted({key for episode in episodes for key in episode.detectors_reported})
    rates = {}
    for key in detectors:
        reporting = [episode for episode in episodes if key in episode.detectors_reported]
        rates[key] = sum(key in episode.detectors_fired for episode in reporting) / len(reporting)
    return rates


def _write_outputs(
    cfg: SkillsToolConfig,
    directory: Path,
    statistics: DatasetSkillStatistics,
    report: dict,
    rollouts: dict[int, list[ForcedSkillEpisode]] | None,
) -> None:
    word_counts, used = statistics.word_counts, statistics.usage.used_skills
    (directory / REPORT_FILE).write_text(json.dumps(report, indent=2))
    heatmap = plots.plot_skill_word_heatmap(word_counts, used, cfg.heatmap_max_words)
    plots.save_figure(heatmap, directory / HEATMAP_FILE)
    plots.save_figure(plots.plot_codebook_usage(statistics.usage), directory / CODEBOOK_USAGE_FILE)
    used_phases = [phase for phase in statistics.phases if phase.skill in used]
    plots.save_figure(plots.plot_skill_phases(used_phases), directory / SKILL_PHASES_FILE)
    for skill in used:
        counts = zip(word_counts.words, word_counts.counts[skill], strict=True)
        frequencies = {word: int(count) for word, count in counts if count}
        path = directory / WORDCLOUD_FILE.format(skill=skill)
        plots.save_wordcloud(frequencies, path, cfg.wordcloud_width, cfg.wordcloud_height, cfg.seed)
    for skill, episodes in (rollouts or {}).items():
        strip = plots.plot_rollout_strip(skill, episodes)
        plots.save_figure(strip, directory / ROLLOUT_FILE.format(skill=skill))


def check_output_dir(output_dir: Path, overwrite: bool) -> None:
    """Refuse an existing, non-empty `output_dir`, unless `overwrite` and it holds an earlier run's output."""
    if not output_dir.exists() or (output_dir.is_dir() and not any(output_dir.iterdir())):
        return
    if not overwrite:
        raise SkillsToolError(f"--output_dir {output_dir} exists; pass --overwrite=true to replace it")
    if not (output_dir / REPORT_FILE).is_file():
        raise SkillsToolError(
            f"--output_dir {output_dir} holds no {REPORT_FILE} of an earlier run; "
            "refusing to replace it, even with --overwrite"
        )


@contextmanager
def staged_output_dir(output_dir: Path) -> Iterator[Path]:
    """Yield an empty directory beside `output_dir`; on a clean exit it replaces `output_dir`.

    Whatever leaves the block early (an error, Ctrl-C), `output_dir` is left as it was.
    """
    output_dir = output_dir.absolute()
    output_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{output_dir.name}.incomplete-", dir=output_dir.parent))
    try:
        yield staging
        if output_dir.exists():
            replaced = Path(tempfile.mkdtemp(prefix=f".{output_dir.name}.replaced-", dir=output_dir.parent))
            output_dir.rename(replaced / output_dir.name)
            staging.rename(output_dir)
            shutil.rmtree(replaced)
        else:
            staging.rename(output_dir)
    finally:
        if staging.exists():
            shutil.rmtree(staging)


@parser.wrap()
def skills_main(cfg: SkillsToolConfig) -> dict:
    return run(cfg)


def _fail(message: object) -> int:
    one_line = " ".join(str(message).split())
    print(f"{PROG}: error: {one_line}", file=sys.stderr)
    return EXIT_USER_ERROR


def main() -> int:
    register_third_party_plugins()
    with console_logging():
        try:
            skills_main()
        except ParsingError as err:  # raised around an error from the config's __post_init__
            return _fail(err.__cause__ or err)
        except SkillsToolError as err:
            return _fail(err)
        except KeyboardInterrupt:
            print(f"{PROG}: interrupted; --output_dir was left as it was", file=sys.stderr)
            return EXIT_INTERRUPTED
    return 0


if __name__ == "__main__":
    sys.exit(main())
