"""`skilldiffuser-convert`: turn LOReL and Meta-World MT10 demos into LeRobotDataset v3.

Examples:

```shell
skilldiffuser-convert lorel --hdf5=may_08_sawyer_50k/data.hdf5 --labels=may_08_sawyer_50k/labels.csv \
    --repo_id=me/lorel_sawyer --root=datasets/lorel_sawyer
skilldiffuser-convert mt10 --repo_id=me/mt10 --root=datasets/mt10 --workers=8 --push_to_hub
skilldiffuser-convert lorel [...] --num_shards=4 --shard_index=0 --root=shards/0   # one machine's share
skilldiffuser-convert aggregate --shards=shards/0,shards/1,shards/2,shards/3 --repo_id=me/lorel --root=datasets/lorel
skilldiffuser-convert lorel-collect --episodes=1000 --out=datasets/lorel_generated --workers=2
skilldiffuser-convert lorel --help
```

Options are draccus-style `--key=value`; a boolean option may also be given bare (`--overwrite`).
User errors print one line and exit with status 2; an interrupted run exits with status 130.
"""

import sys
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields

import draccus
from draccus.utils import DecodingError, ParsingError

from dataset_conversion.configs import AggregateConfig, LorelCollectConfig, LorelConvertConfig, Mt10ConvertConfig
from dataset_conversion.errors import ConversionInputError
from lerobot_skilldiffuser.console_logging import console_logging

PROG = "skilldiffuser-convert"
EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT, what shells report for Ctrl-C


# The converters import lerobot (torch) and metaworld, which take seconds: import them only when
# their subcommand runs, so that `--help` is instant and spawned rollout workers stay light.
def _run_lorel(cfg: LorelConvertConfig) -> None:
    from dataset_conversion.lorel import convert_lorel

    convert_lorel(cfg)


def _run_mt10(cfg: Mt10ConvertConfig) -> None:
    from dataset_conversion.mt10 import convert_mt10

    convert_mt10(cfg)


def _run_aggregate(cfg: AggregateConfig) -> None:
    from dataset_conversion.aggregate import aggregate_shards

    aggregate_shards(cfg)


def _run_lorel_collect(cfg: LorelCollectConfig) -> None:
    from dataset_conversion.lorel_collect import collect_lorel

    collect_lorel(cfg)


@dataclass(frozen=True)
class Subcommand:
    config_class: type
    run: Callable[[typing.Any], None]
    summary: str


SUBCOMMANDS = {
    "lorel": Subcommand(LorelConvertConfig, _run_lorel, "Convert the LOReL dataset (data.hdf5 + labels.csv)."),
    "mt10": Subcommand(Mt10ConvertConfig, _run_mt10, "Collect Meta-World MT10 demos from scripted experts."),
    "aggregate": Subcommand(
        AggregateConfig, _run_aggregate, "Merge datasets converted as shards (--num_shards) into one."
    ),
    "lorel-collect": Subcommand(
        LorelCollectConfig,
        _run_lorel_collect,
        "Generate LOReL-format data (data.hdf5 + labels.csv) in the rebuilt LOReL env.",
    ),
}


def _usage() -> str:
    lines = [
        f"usage: {PROG} {{{','.join(SUBCOMMANDS)}}} [--key=value ...]",
        "",
        "Convert robot demonstrations into LeRobotDataset v3.",
        "",
        "subcommands:",
        *(f"  {name:<14}{sub.summary}" for name, sub in SUBCOMMANDS.items()),
        "",
        f"Run `{PROG} SUBCOMMAND --help` for the options of a subcommand.",
    ]
    return "\n".join(lines)


def _expand_bare_flags(config_class: type, args: Sequence[str]) -> list[str]:
    """Rewrite a bare boolean `--flag` as `--flag=true`, which is what draccus parses."""
    hints = typing.get_type_hints(config_class)
    bool_flags = {f"--{field.name}" for field in fields(config_class) if hints[field.name] is bool}
    return [f"{arg}=true" if arg in bool_flags else arg for arg in args]


def _fail(message: object) -> int:
    one_line = " ".join(str(message).split())
    print(f"{PROG}: error: {one_line}", file=sys.stderr)
    return EXIT_USER_ERROR


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args:
        print(_usage(), file=sys.stderr)
        return EXIT_USER_ERROR
    if args[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, options = args[0], args[1:]
    if name not in SUBCOMMANDS:
        return _fail(f"unknown subcommand {name!r}; expected one of: {', '.join(SUBCOMMANDS)}")
    subcommand = SUBCOMMANDS[name]

    try:
        cfg = draccus.parse(
            config_class=subcommand.config_class,
            args=_expand_bare_flags(subcommand.config_class, options),
            prog=f"{PROG} {name}",
        )
    except ParsingError as err:  # raised around a ValueError from the config's __post_init__
        return _fail(err.__cause__ or err)
    except DecodingError as err:
        return _fail(err)

    with console_logging():
        try:
            subcommand.run(cfg)
        except ConversionInputError as err:
            return _fail(err)
        except KeyboardInterrupt:
            print(f"{PROG}: interrupted; --root was left as it was, and the same command resumes", file=sys.stderr)
            return EXIT_INTERRUPTED
    return 0


if __name__ == "__main__":
    sys.exit(main())
