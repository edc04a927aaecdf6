"""SkillDiffuser (Liang et al., CVPR 2024) as a LeRobot policy plugin.

Importing this package registers the `skilldiffuser` policy type and its processor steps with
lerobot; `lerobot-train --policy.type=skilldiffuser` finds it through the
`lerobot_policy_skilldiffuser` distribution.
"""

from .configuration_skilldiffuser import SkillDiffuserConfig
from .processor_skilldiffuser import InstructionCheckProcessorStep, make_skilldiffuser_pre_post_processors

__all__ = ["InstructionCheckProcessorStep", "SkillDiffuserConfig", "make_skilldiffuser_pre_post_processors"]
