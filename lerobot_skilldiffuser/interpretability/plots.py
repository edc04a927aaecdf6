"""The paper's skill figures: skill-word heat map (Fig. 5/6), word clouds (Fig. 7/8), codebook usage
and forced-skill rollout strips (Fig. 10); and where in the episodes each skill is chosen.

Figures are built with matplotlib's object-oriented API (`Figure`, no pyplot), so no GUI backend
or global state is involved.
"""

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from wordcloud import WordCloud

from ..skill_statistics import CodebookUsage, SkillPhase, SkillWordCounts, diagonal_order, normalize_columns
from .rollouts import ForcedSkillEpisode

# Layout: inches per heat-map cell and per rollout frame, plus room for labels and titles.
HEATMAP_CELL_INCHES = (0.45, 0.28)
HEATMAP_MARGIN_INCHES = (2.5, 1.5)
BAR_WIDTH_INCHES = 0.35
BAR_HEIGHT_INCHES = 3.0
STRIP_FRAME_INCHES = 1.6
STRIP_LABEL_INCHES = 2.0
STRIP_TITLE_INCHES = 0.8
PHASES_WIDTH_INCHES = 9.0
PHASES_ROW_INCHES = 0.9
# Vertical offsets, within an instruction's row, of its skills taken in order of progress: neighbours
# alternate between them so that the labels of skills chosen at about the same progress do not overlap.
PHASES_ROW_OFFSETS = (-0.25, 0.0, 0.25)
PHASES_PROGRESS_MARGIN = 0.05  # room left and right of progress 0 and 1
PHASES_LABEL_POINTS = 5  # a skill's label sits this many points above its marker
DPI = 120
NO_WORDS = "no words outside the stop list"


def plot_skill_word_heatmap(
    word_counts: SkillWordCounts, skills: list[int], max_words: int | None = None
) -> Figure:
    """Words x skills, each skill column normalised to sum to 1 over the words shown.

    Only `skills` get a column and only the `max_words` most frequent words (all if None) a row.
    Rows and columns are ordered so that the mass lies along a diagonal (`diagonal_order`).
    """
    if not word_counts.words:
        return _note_figure(NO_WORDS, HEATMAP_MARGIN_INCHES)
    shares = normalize_columns(word_counts.counts[skills, :max_words].T)  # (num_words, num_skills)
    rows, columns = diagonal_order(shares)
    words = [word_counts.words[w] for w in rows]
    width = HEATMAP_MARGIN_INCHES[0] + HEATMAP_CELL_INCHES[0] * len(skills)
    height = HEATMAP_MARGIN_INCHES[1] + HEATMAP_CELL_INCHES[1] * len(words)
    figure = Figure(figsize=(width, height), layout="constrained")
    axes = figure.subplots()
    image = axes.imshow(shares[np.ix_(rows, columns)], aspect="auto", cmap="viridis", interpolation="nearest")
    axes.set_xticks(range(len(skills)), [str(skills[c]) for c in columns])
    axes.set_yticks(range(len(words)), words)
    axes.set_xlabel("skill")
    axes.set_title("word frequency per skill")
    figure.colorbar(image, ax=axes, label="share of the skill's words")
    return figure


def plot_codebook_usage(usage: CodebookUsage) -> Figure:
    num_skills = len(usage.counts)
    width = HEATMAP_MARGIN_INCHES[0] + BAR_WIDTH_INCHES * num_skills
    figure = Figure(figsize=(width, BAR_HEIGHT_INCHES), layout="constrained")
    axes = figure.subplots()
    axes.bar(range(num_skills), usage.counts)
    axes.set_xticks(range(num_skills))
    axes.set_xlabel("skill")
    axes.set_ylabel("planning points")
    axes.set_title(f"{usage.codes_used} of {num_skills} skills used, perplexity {usage.perplexity:.2f}")
    return figure


def plot_skill_phases(phases: list[SkillPhase]) -> Figure:
    """One row per instruction: each skill it serves most, at its mean progress in the episodes (0 at
    the first plan, 1 at the last), with one standard deviation either side and its index as label."""
    instructions = sorted({phase.instruction for phase in phases})
    height = HEATMAP_MARGIN_INCHES[1] + PHASES_ROW_INCHES * len(instructions)
    figure = Figure(figsize=(PHASES_WIDTH_INCHES, height), layout="constrained")
    axes = figure.subplots()
    for row, instruction in enumerate(instructions):
        served = [phase for phase in phases if phase.instruction == instruction]
        for rank, phase in enumerate(sorted(served, key=lambda phase: phase.mean_progress)):
            y = row + PHASES_ROW_OFFSETS[rank % len(PHASES_ROW_OFFSETS)]
            axes.errorbar(phase.mean_progress, y, xerr=phase.std_progress, fmt="o", color=f"C{row % 10}", capsize=3)
            label_at = (0, PHASES_LABEL_POINTS)
            axes.annotate(
                str(phase.skill), (phase.mean_progress, y), xytext=label_at, textcoords="offset points", ha="center"
            )
    axes.set_yticks(range(len(instructions)), instructions)
    axes.set_ylim(-0.5, len(instructions) - 0.5)  # each row one unit high, its skills within it
    axes.set_xlim(-PHASES_PROGRESS_MARGIN, 1 + PHASES_PROGRESS_MARGIN)
    axes.invert_yaxis()
    axes.set_xlabel("progress in the episode (first plan 0, last plan 1)")
    axes.set_title("where each skill is chosen, under the instruction it serves most")
    return figure


def save_wordcloud(frequencies: dict[str, int], path: Path, width: int, height: int, seed: int) -> None:
    """A word cloud whose word sizes follow `frequencies`; a note instead when there is no word."""
    if frequencies:
        cloud = WordCloud(width=width, height=height, background_color="white", random_state=seed)
        cloud.generate_from_frequencies(frequencies).to_file(str(path))
        return
    save_figure(_note_figure(NO_WORDS, (width / DPI, height / DPI)), path)


def plot_rollout_strip(skill: int, episodes: list[ForcedSkillEpisode]) -> Figure:
    """One row of frames per episode, labelled with its instruction, seed and the detectors that fired."""
    columns = max(len(episode.frame_steps) for episode in episodes)
    width = STRIP_LABEL_INCHES + STRIP_FRAME_INCHES * columns
    height = STRIP_TITLE_INCHES + STRIP_FRAME_INCHES * len(episodes)
    figure = Figure(figsize=(width, height), layout="constrained")
    grid = figure.subplots(len(episodes), columns, squeeze=False)
    for row, episode in zip(grid, episodes, strict=True):
        for column, (axes, step) in enumerate(zip(row, episode.frame_steps, strict=False)):
            axes.imshow(episode.frames[column])
            axes.set_xticks([])
            axes.set_yticks([])
            axes.set_title(f"step {step}", fontsize="small")
        for axes in row[len(episode.frame_steps) :]:
            axes.set_axis_off()
        row[0].set_ylabel(_episode_label(episode), fontsize="small")
    figure.suptitle(f"skill {skill} forced at every plan")
    return figure


def _episode_label(episode: ForcedSkillEpisode) -> str:
    if not episode.detectors_reported:
        detectors = "no detectors reported"
    else:
        detectors = "fired: " + (", ".join(episode.detectors_fired) or "none")
    ended = f"ended at step {episode.steps}" if episode.episode_ended else f"{episode.steps} steps"
    return f"{episode.instruction}\nseed {episode.seed}, {ended}\n{detectors}"


def save_figure(figure: Figure, path: Path) -> None:
    figure.savefig(path, dpi=DPI)


def _note_figure(text: str, size_inches: tuple[float, float]) -> Figure:
    figure = Figure(figsize=size_inches)
    figure.text(0.5, 0.5, text, ha="center", va="center")
    return figure
