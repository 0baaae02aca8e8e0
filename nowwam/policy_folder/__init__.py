"""One portable policy format: a folder (or hub repository) that rebuilds a ready TorchRL policy.

Sits above the method (``modules/``) and the data layer (``data/``) and below
training and evaluation, so both can write and load it: training saves it
(``nowwam.training.export``), the evaluation harness loads it by path.

* :class:`NowWAMPolicy` -- ``save_pretrained`` / ``from_pretrained`` / ``push_to_hub``;
* :func:`~nowwam.policy_folder.assemble.assemble_policy` -- the one function
  that builds a policy from its document, weights and normaliser (a run
  folder's checkpoints use it too);
* :class:`EncoderSpec`, :data:`POLICY_FIELDS`, :func:`check_recipe`.
"""
from nowwam.policy_folder.assemble import WeightsMismatchError, assemble_policy, safetensors_shapes
from nowwam.policy_folder.document import FORMAT_VERSION, POLICY_FORMAT, policy_document, read_document
from nowwam.policy_folder.folder import FOLDER_FILES, NowWAMPolicy, update_model_card
from nowwam.policy_folder.recipe import POLICY_FIELDS, RecipeMismatchError, check_recipe, derive_recipe
from nowwam.policy_folder.spec import EncoderSpec, resolve_part

__all__ = ["NowWAMPolicy", "EncoderSpec", "assemble_policy", "policy_document", "read_document", "POLICY_FORMAT",
           "FORMAT_VERSION", "FOLDER_FILES", "POLICY_FIELDS", "RecipeMismatchError", "check_recipe", "derive_recipe",
           "resolve_part", "safetensors_shapes", "WeightsMismatchError", "update_model_card"]
