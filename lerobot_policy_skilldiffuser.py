"""Import hook for lerobot's plugin discovery.

`lerobot.utils.import_utils.register_third_party_plugins()` imports each installed
distribution named `lerobot_policy_*` under its own name. Importing this module imports
`lerobot_skilldiffuser`, which registers the `skilldiffuser` policy with lerobot.
"""

import lerobot_skilldiffuser  # noqa: F401
