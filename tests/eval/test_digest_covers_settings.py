"""The policy digest of evaluation records covers everything that changes the actions, not only ``state_dict``."""
from __future__ import annotations

import shutil

import torch

from nowwam.eval.identity import weights_digest
from nowwam.eval.policies import RandomChunkPolicy
from nowwam.policy_folder import NowWAMPolicy
from tests.policy_folder.test_policy_folder_hub import _policy


def test_policies_differing_only_in_a_plain_attribute_get_different_digests():
    assert weights_digest(RandomChunkPolicy(scale=1.0)) != weights_digest(RandomChunkPolicy(scale=0.5))
    assert weights_digest(RandomChunkPolicy(scale=0.5)) == weights_digest(RandomChunkPolicy(scale=0.5))


def test_a_policy_folder_digest_covers_its_normaliser_rule_precision_and_config(tmp_path):
    _policy().save_pretrained(tmp_path / "p")
    base = NowWAMPolicy.from_pretrained(tmp_path / "p")
    digest = weights_digest(base)
    # the same weights and statistics, another normaliser rule (a plain attribute, not a buffer)
    clamped = NowWAMPolicy.from_pretrained(tmp_path / "p")
    clamped.actor.normalizer.clamp = 5.0
    assert weights_digest(clamped) != digest
    assert weights_digest(NowWAMPolicy.from_pretrained(tmp_path / "p", precision="bf16")) != digest
    other = NowWAMPolicy.from_pretrained(tmp_path / "p")
    other.config = {**other.config, "data": {**other.config["data"], "image_size": 64}}
    assert weights_digest(other) != digest


def test_the_digest_does_not_depend_on_where_the_folder_is_or_on_its_model_card(tmp_path):
    """Two shards on two machines (the folder at another path) still merge; a later evaluation table changes nothing."""
    from nowwam.modules.encoders import Flux2LatentEncoder
    from nowwam.policy_folder import EncoderSpec, update_model_card
    from tests.policy_folder.test_policy_folder_hub import SPEC

    Flux2LatentEncoder.tiny(seed=5).save_pretrained(tmp_path / "stack")
    _policy(EncoderSpec(**{**SPEC.__dict__, "vae": str(tmp_path / "stack")})).save_pretrained(tmp_path / "a")
    shutil.copytree(tmp_path / "a", tmp_path / "elsewhere" / "b")
    digest = weights_digest(NowWAMPolicy.from_pretrained(tmp_path / "a"))
    assert weights_digest(NowWAMPolicy.from_pretrained(tmp_path / "elsewhere" / "b")) == digest
    update_model_card(tmp_path / "a", eval_table="libero_object  9/10")
    assert weights_digest(NowWAMPolicy.from_pretrained(tmp_path / "a")) == digest
    on_gpu_or_not = NowWAMPolicy.from_pretrained(tmp_path / "a").to(torch.device("cpu"))
    assert weights_digest(on_gpu_or_not) == digest


def test_acting_does_not_change_a_policys_digest(tmp_path):
    """The digest names the policy, not its state: a resumed evaluation of the same object is the same run."""
    from tests.policy_folder.test_policy_folder_hub import _obs

    _policy().save_pretrained(tmp_path / "p")
    policy = NowWAMPolicy.from_pretrained(tmp_path / "p")
    before = weights_digest(policy)
    for _ in range(2):  # the head's seeded generator advances at each call
        policy(_obs())
    assert weights_digest(policy) == before
