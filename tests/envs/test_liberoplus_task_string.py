"""LIBERO-Plus task string: suffix stripped (default) or verbatim, as the authors passed it."""
import pytest

pytest.importorskip("liberoplus")

from nowwam.envs.liberoplus import (  # noqa: E402
    liberoplus_protocol,
    make_liberoplus_env,
    strip_instruction_suffix,
    task_instruction,
    verbatim_instruction,
)


def test_verbatim_keeps_the_suffix_and_stripping_recovers_the_base():
    tasks = liberoplus_protocol(["libero_object"], ["camera", "language"])
    cam = next(t for t in tasks if t.category == "camera")
    assert verbatim_instruction(cam) != task_instruction(cam)
    assert "view" in verbatim_instruction(cam)
    assert strip_instruction_suffix(verbatim_instruction(cam)) == task_instruction(cam)
    lang = next(t for t in tasks if t.category == "language")
    assert verbatim_instruction(lang) == task_instruction(lang)


def test_bad_task_string_is_refused():
    with pytest.raises(ValueError, match="task_string must be 'stripped' or 'verbatim'"):
        make_liberoplus_env("libero_object", 0, task_string="raw")
