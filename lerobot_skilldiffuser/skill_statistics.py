"""Skill statistics: words per skill, codebook usage and how much the skill tells about the instruction.

Pure functions of the skill index at each planning point and the instruction it was predicted for.
Words come from plain lowercase word splitting of the instruction, independent of the model's
tokenizer; stop words are dropped.
"""

import re
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

# Function words that name no object, direction or action. Direction and state words ("up",
# "down", "on", "off", "in", "out", "left") are deliberately kept: they tell robot skills apart.
DEFAULT_STOP_WORDS = (
    "a",
    "an",
    "the",
    "and",
    "or",
    "then",
    "to",
    "of",
    "for",
    "with",
    "by",
    "at",
    "from",
    "as",
    "it",
    "its",
    "this",
    "that",
    "these",
    "those",
    "is",
    "are",
    "be",
    "so",
    "some",
    "please",
)

# Runs of letters and digits, with inner apostrophes kept ("don't"); everything else separates words.
WORD_PATTERN = re.compile(r"[^\W_]+(?:'[^\W_]+)*")


def tokenize(text: str, stop_words: Sequence[str] = DEFAULT_STOP_WORDS) -> list[str]:
    """Lowercase words of `text`, in order, without the stop words."""
    stop = {word.lower() for word in stop_words}
    return [word for word in WORD_PATTERN.findall(text.lower()) if word not in stop]


@dataclass
class SkillWordCounts:
    """How often each word occurs in the instructions behind each skill.

    `counts[k, w]` sums, over the planning points where skill k was chosen, the occurrences of
    `words[w]` in that point's instruction. Words are sorted by total count, then alphabetically.
    """

    words: list[str]
    counts: np.ndarray  # (num_skills, num_words), int


def skill_word_counts(
    skills: Sequence[int],
    instructions: Sequence[str],
    num_skills: int,
    stop_words: Sequence[str] = DEFAULT_STOP_WORDS,
) -> SkillWordCounts:
    """Skill x word count matrix from one skill index and one instruction per planning point."""
    if len(skills) != len(instructions):
        raise ValueError(f"Need one instruction per skill index. Got {len(skills)=} and {len(instructions)=}")
    per_skill = [Counter() for _ in range(num_skills)]
    words_of = {text: tokenize(text, stop_words) for text in set(instructions)}
    for skill, text in zip(skills, instructions, strict=True):
        per_skill[skill].update(words_of[text])
    totals = sum(per_skill, Counter())
    words = sorted(totals, key=lambda word: (-totals[word], word))
    counts = np.array([[counter[word] for word in words] for counter in per_skill], dtype=np.int64)
    return SkillWordCounts(words=words, counts=counts.reshape(num_skills, len(words)))


def normalize_columns(matrix: np.ndarray) -> np.ndarray:
    """Divide each column by its sum; all-zero columns stay zero."""
    totals = matrix.sum(axis=0, keepdims=True)
    return np.divide(matrix, totals, out=np.zeros(matrix.shape, dtype=float), where=totals > 0)


def diagonal_order(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row and column orders of a (rows, columns) matrix that put its mass on a diagonal.

    Columns are sorted by the row where they peak (rows taken in their given order), then rows by
    the column where they peak; ties go to the larger peak. Columns that peak on the same row end
    up side by side, and each column's strongest rows sit together, column after column.
    """
    columns = np.lexsort((-matrix.max(axis=0), matrix.argmax(axis=0)))
    reordered = matrix[:, columns]
    rows = np.lexsort((-reordered.max(axis=1), reordered.argmax(axis=1)))
    return rows, columns


@dataclass
class TopWord:
    word: str
    count: int
    # Share of the skill's word occurrences.
    frequency: float


def top_words(word_counts: SkillWordCounts, skill: int, n: int) -> list[TopWord]:
    """The `n` most frequent words of `skill`, most frequent first (ties alphabetically)."""
    row = word_counts.counts[skill]
    total = int(row.sum())
    order = sorted(np.flatnonzero(row), key=lambda w: (-row[w], word_counts.words[w]))[:n]
    return [TopWord(word_counts.words[w], int(row[w]), float(row[w] / total)) for w in order]


def entropy(probabilities: np.ndarray) -> float:
    """Shannon entropy in nats of a distribution (zeros allowed)."""
    p = probabilities[probabilities > 0]
    return max(float(-(p * np.log(p)).sum()), 0.0)


# A skill is used when it holds at least this share of the assignments. One definition for the
# training log (a batch's codes), the skills tool (the planning points') and the model card (the
# codebook's EMA counts, which are never exactly zero).
USED_SKILL_MIN_SHARE = 0.01


@dataclass
class CodebookUsage:
    """How often each skill code was chosen."""

    counts: list[float]  # (num_skills,) assignments per skill (EMA counts are fractional)
    probabilities: list[float]  # (num_skills,), sums to 1 (all zero without assignments)
    # exp(entropy of `probabilities`): the effective number of codes, in [1, num_skills].
    perplexity: float
    codes_used: int  # skills holding at least USED_SKILL_MIN_SHARE of the assignments
    used_skills: list[int]


def usage_from_counts(counts: Sequence[float]) -> CodebookUsage:
    counts = np.asarray(counts)
    total = counts.sum()
    probabilities = counts / total if total > 0 else np.zeros(len(counts))
    used = np.flatnonzero(probabilities >= USED_SKILL_MIN_SHARE)
    return CodebookUsage(
        counts=counts.tolist(),
        probabilities=probabilities.tolist(),
        perplexity=float(np.exp(entropy(probabilities))),
        codes_used=len(used),
        used_skills=used.tolist(),
    )


def codebook_usage(skills: Sequence[int], num_skills: int) -> CodebookUsage:
    """The usage of the skill chosen at each planning point (or batch sample)."""
    return usage_from_counts(np.bincount(np.asarray(skills, dtype=np.int64), minlength=num_skills))


@dataclass
class SkillPurity:
    """Mutual information between the skill S and the instruction I over the planning points.

    `nmi` = I(S; I) / ((H(S) + H(I)) / 2), the arithmetic-mean normalisation (equal to the
    V-measure). It is 1 exactly when instructions and skills correspond one to one, 0 when the skill
    is independent of the instruction, and in between when several instructions share a skill or
    one instruction uses several skills; the two directions are told apart by:
    - `homogeneity` = I / H(I): 1 when every skill serves a single instruction (shared skills lower it);
    - `completeness` = I / H(S): 1 when every instruction always gets the same skill.
    Instructions are compared as exact strings. A ratio over a zero entropy (a single instruction,
    or a single skill) is 1, as in scikit-learn: one instruction served by several skills has
    homogeneity 1, completeness 0 and nmi 0.
    """

    nmi: float
    homogeneity: float
    completeness: float
    mutual_information: float  # nats
    skill_entropy: float  # nats
    instruction_entropy: float  # nats
    num_instructions: int


def skill_instruction_purity(skills: Sequence[int], instructions: Sequence[str]) -> SkillPurity:
    if len(skills) != len(instructions) or not skills:
        raise ValueError(
            f"Need one instruction per skill index, at least one. Got {len(skills)=} and {len(instructions)=}"
        )
    _, skill_ids = np.unique(np.asarray(skills), return_inverse=True)
    names, instruction_ids = np.unique(np.asarray(instructions, dtype=object), return_inverse=True)
    joint = np.zeros((len(names), skill_ids.max() + 1))  # (num_instructions, num_skills_used)
    np.add.at(joint, (instruction_ids, skill_ids), 1.0)
    joint /= joint.sum()
    p_instruction, p_skill = joint.sum(axis=1), joint.sum(axis=0)
    h_instruction, h_skill = entropy(p_instruction), entropy(p_skill)
    outer = np.outer(p_instruction, p_skill)
    nonzero = joint > 0
    mutual_information = max(float((joint[nonzero] * np.log(joint[nonzero] / outer[nonzero])).sum()), 0.0)
    return SkillPurity(
        nmi=_ratio(2 * mutual_information, h_skill + h_instruction),
        homogeneity=_ratio(mutual_information, h_instruction),
        completeness=_ratio(mutual_information, h_skill),
        mutual_information=mutual_information,
        skill_entropy=h_skill,
        instruction_entropy=h_instruction,
        num_instructions=len(names),
    )


def _ratio(information: float, entropy_sum: float) -> float:
    """information / entropy clipped to [0, 1]; 1 when the entropy is 0 (nothing to explain)."""
    if np.isclose(entropy_sum, 0.0):
        return 1.0
    return float(np.clip(information / entropy_sum, 0.0, 1.0))


@dataclass
class SkillPhase:
    """Where in its episodes a skill is chosen, and which instruction it serves most.

    A planning point's progress is its position among its episode's planning points: 0 at the
    first plan, 1 at the last (0 in an episode of a single plan).
    """

    skill: int
    planning_points: int
    mean_progress: float
    std_progress: float
    instruction: str  # the instruction it is chosen for most often (ties: the first alphabetically)
    instruction_share: float  # share of its planning points that have that instruction


def episode_progress(num_points: int) -> np.ndarray:
    """(num_points,) positions in [0, 1] of an episode's planning points, evenly spaced."""
    return np.linspace(0.0, 1.0, num_points) if num_points > 1 else np.zeros(num_points)


def skill_phases(episodes: Sequence[tuple[str, Sequence[int]]]) -> list[SkillPhase]:
    """Per skill chosen at least once, in skill order: its progress in the episodes and its instruction.

    `episodes` holds one (instruction, skill at each planning point in order) pair per episode.
    """
    progress: dict[int, list[float]] = {}
    instructions: dict[int, Counter] = {}
    for instruction, skills in episodes:
        for skill, position in zip(skills, episode_progress(len(skills)), strict=True):
            progress.setdefault(skill, []).append(float(position))
            instructions.setdefault(skill, Counter())[instruction] += 1
    phases = []
    for skill in sorted(progress):
        positions = np.asarray(progress[skill])
        instruction, count = min(instructions[skill].items(), key=lambda item: (-item[1], item[0]))
        phases.append(
            SkillPhase(
                skill=skill,
                planning_points=len(positions),
                mean_progress=float(positions.mean()),
                std_progress=float(positions.std()),
                instruction=instruction,
                instruction_share=count / len(positions),
            )
        )
    return phases
