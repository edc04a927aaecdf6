"""SkillDiffuser (Liang et al., CVPR 2024) as a LeRobot policy plugin.

Importing this package registers the `skilldiffuser` policy type, its processor steps and the
`lorel` and `mt10` evaluation envs with lerobot; `lerobot-train --policy.type=skilldiffuser` finds it through the
`lerobot_policy_skilldiffuser` distribution. It also gives lerobot 0.6.1's datasets the upstream fix of their
delta-timestamp queries, for every policy in the process (`column_queries`).
"""

from . import column_queries
from .configuration_skilldiffuser import SkillDiffuserConfig
from .envs import LorelEnvConfig, MT10EnvConfig
from .processor_skilldiffuser import InstructionCheckProcessorStep, make_skilldiffuser_pre_post_processors

column_queries.install()

__all__ = [
    "InstructionCheckProcessorStep",
    "LorelEnvConfig",
    "MT10EnvConfig",
    "SkillDiffuserConfig",
    "make_skilldiffuser_pre_post_processors",
]
