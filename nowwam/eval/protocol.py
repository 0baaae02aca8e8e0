"""The evaluation protocols, where the harness's users look for them: defined in :mod:`nowwam.envs.protocol`."""
from nowwam.envs.protocol import EVAL_PROTOCOLS, RENAMED_PROTOCOLS, TASK_STRINGS, protocol_env_options

__all__ = ["EVAL_PROTOCOLS", "RENAMED_PROTOCOLS", "protocol_env_options", "TASK_STRINGS"]
