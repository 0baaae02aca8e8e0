"""The importer says what it made: no silent random encoders (issue "Policies and runs as users keep and share
them", item 7: without ``--vae`` / ``--text-encoder`` it wrote tiny random encoders and the folder failed on its
first call with a text-dimension mismatch)."""
from __future__ import annotations

import json
import logging

import pytest
import torch
from tensordict import TensorDict

from nowwam.keys import ACTION_CHUNK_KEY, IMAGE_KEY, STATE_KEY, WRIST_IMAGE_KEY
from nowwam.modules.encoders import Flux2LatentEncoder, Qwen3TextEncoder
from nowwam.policy_folder import EncoderSpec, NowWAMPolicy
from nowwam.policy_folder.import_authors import import_authors, main
from tests.policy_folder.test_import_authors import SPEC, A, P, _arch, _their_state, _write


def _obs() -> TensorDict:
    return TensorDict({IMAGE_KEY: torch.randint(0, 256, (1, 3, 40, 40), dtype=torch.uint8),
                       WRIST_IMAGE_KEY: torch.randint(0, 256, (1, 3, 40, 40), dtype=torch.uint8),
                       STATE_KEY: torch.rand(1, P), "language_instruction": ["pick up the bowl"]}, [1])


def _cli_inputs(tmp_path):
    src = _write(tmp_path / "theirs", _their_state())
    arch = tmp_path / "transformer.json"
    arch.write_text(json.dumps(_arch()))
    return src, arch


def test_the_command_line_refuses_to_write_random_encoders_and_names_the_flags(tmp_path, capsys):
    src, arch = _cli_inputs(tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        main([str(src), str(tmp_path / "ours"), "--transformer-config", str(arch), "--image-size", "32"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "--vae and --text-encoder required" in err
    assert "names no 'text_encoder'" in err
    assert not (tmp_path / "ours").exists()


def test_encoders_that_do_not_fit_the_checkpoint_are_refused_before_writing(tmp_path):
    src = _write(tmp_path / "theirs", _their_state())
    wide = EncoderSpec(image_size=32, tiny_text={"hidden_size": 32, "head_dim": 8}, text_hidden_layers=(1, 2, 3))
    with pytest.raises(ValueError, match=r"the encoders do not fit the checkpoint: the tiny random encoder "
                                         r"\(text_encoder\) gives 96 text features, the checkpoint reads 48.*"
                                         r"--text-encoder"):
        import_authors(src, tmp_path / "ours", encoders=wide, backbone_config=_arch())
    assert not (tmp_path / "ours").exists()


def test_a_folder_with_random_encoders_says_so_in_its_card_and_on_the_console(tmp_path, caplog):
    src = _write(tmp_path / "theirs", _their_state())
    with caplog.at_level(logging.WARNING, logger="nowwam.policy_folder.import_authors"):
        policy = import_authors(src, tmp_path / "ours", encoders=SPEC, backbone_config=_arch())
    assert "RANDOM VAE and text encoder" in caplog.text
    card = (tmp_path / "ours" / "README.md").read_text()
    assert "RANDOM VAE and text encoder" in card and "not the ones the checkpoint was trained with" in card
    assert policy(_obs())[ACTION_CHUNK_KEY].shape == (1, 16, A)  # and it runs


def test_with_the_flags_the_folder_holds_those_encoders_and_acts(tmp_path, capsys):
    src, arch = _cli_inputs(tmp_path)
    pipe = tmp_path / "pipeline"  # a local pipeline layout standing in for the hub ids
    Flux2LatentEncoder.tiny().save_pretrained(pipe)
    text = Qwen3TextEncoder.tiny(hidden_size=16, head_dim=8)
    text.model.save_pretrained(pipe / "text_encoder")
    text.tokenizer.save_pretrained(pipe / "tokenizer")
    assert main([str(src), str(tmp_path / "ours"), "--transformer-config", str(arch), "--image-size", "32",
                 "--vae", str(pipe), "--text-encoder", str(pipe)]) == 0
    assert "policy folder written" in capsys.readouterr().out
    loaded = NowWAMPolicy.from_pretrained(tmp_path / "ours")
    assert "RANDOM" not in (tmp_path / "ours" / "README.md").read_text()
    assert loaded(_obs())[ACTION_CHUNK_KEY].shape == (1, 16, A)
