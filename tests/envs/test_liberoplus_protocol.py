"""LIBERO-Plus protocol from the package's task files (fast: no simulator)."""
import pytest

pytest.importorskip("liberoplus")

from nowwam.envs.liberoplus import (  # noqa: E402
    CATEGORIES,
    EXPECTED_CATEGORY_COUNTS,
    EXPECTED_SUITE_COUNTS,
    LIBEROPLUS_SUITES,
    classify_task_name,
    count_tasks,
    liberoplus_protocol,
    strip_instruction_suffix,
    task_instruction,
)


@pytest.fixture(scope="module")
def protocol():
    return liberoplus_protocol()


def test_counts_match_published_protocol(protocol):
    counts = count_tasks(protocol)
    assert len(protocol) == 10030
    assert dict(counts["category"]) == EXPECTED_CATEGORY_COUNTS
    assert dict(counts["suite"]) == EXPECTED_SUITE_COUNTS
    # the published numbers (LIBERO-Plus, github.com/sylvestf/LIBERO-plus), spelled out
    assert [counts["category"][c] for c in CATEGORIES] == [1599, 1550, 1537, 1142, 1076, 1601, 1525]
    assert [counts["suite"][s] for s in LIBEROPLUS_SUITES] == [2402, 2518, 2591, 2519]


def test_every_task_perturbs_one_of_the_ten_base_tasks(protocol):
    for suite in LIBEROPLUS_SUITES:
        bases = {t.base for t in protocol if t.suite == suite}
        assert len(bases) == 10, (suite, sorted(bases))
        assert all(t.base_bddl_file.exists() for t in protocol if t.suite == suite)


def test_filtering(protocol):
    sub = liberoplus_protocol(["libero_goal", "libero_10"], ["noise", "camera"])
    assert {t.suite for t in sub} == {"libero_goal", "libero_10"} and {t.category for t in sub} == {"noise", "camera"}
    assert len(sub) == sum(1 for t in protocol if t.suite in ("libero_goal", "libero_10") and t.category in ("noise", "camera"))
    with pytest.raises(ValueError, match="category"):
        liberoplus_protocol(categories=["weather"])
    with pytest.raises(ValueError, match="suite"):
        liberoplus_protocol(["libero_100"])


def test_noise_levels_cover_five_types_times_ten_severities(protocol):
    noise = [t for t in protocol if t.category == "noise"]
    assert {t.params["noise_type"] for t in noise} == {"motion_blur", "gaussian_blur", "zoom_blur", "fog", "glass_blur"}
    assert {t.level for t in noise} == set(range(1, 11))
    assert {t.level for t in protocol if t.category == "layout" and t.params["kind"] == "moved"} == set(range(1, 6))


def test_instruction_suffix_is_stripped_outside_language(protocol):
    from nowwam.envs.liberoplus import _language_from_name

    # the package's own language for non-language tasks is the file name, suffix included
    name = "pick_up_the_black_bowl_on_the_stove_and_place_it_on_the_plate_view_319_15_100_0_0_initstate_0"
    assert strip_instruction_suffix(" ".join(name.split("_"))) == "pick up the black bowl on the stove and place it on the plate"
    for task in protocol:
        if task.category == "language":
            continue
        raw = _language_from_name(task.name)  # what LIBERO-Plus would hand the policy
        assert raw != task_instruction(task)
        assert strip_instruction_suffix(raw) == task_instruction(task), task.name


def test_language_tasks_use_rewritten_instruction(protocol):
    lang = [t for t in protocol if t.category == "language" and t.suite == "libero_spatial"][:5]
    base_texts = {task_instruction(t) for t in lang}
    assert all(text and "view" not in text for text in base_texts)
    assert " ".join(lang[0].base.split("_")) not in base_texts  # rewritten, not the base task


def test_libero10_scene_prefix_dropped():
    category, base, _ = classify_task_name("LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket_light_3")
    assert category == "light" and base.startswith("LIVING_ROOM_SCENE2")
    from nowwam.envs.liberoplus import LiberoPlusTask

    task = LiberoPlusTask("libero_10", 0, "x", category, base, {})
    assert task_instruction(task) == "put both the alphabet soup and the tomato sauce in the basket"


def test_bad_suite_or_task_gives_a_clear_error():
    # issue 12 item 19: make_liberoplus_env("libero_gaol", 0) gave a bare KeyError, an index out of range an IndexError
    from nowwam.envs.liberoplus import _resolve

    with pytest.raises(ValueError, match="unknown LIBERO-Plus suite 'libero_gaol'; did you mean 'libero_goal'"):
        _resolve("libero_gaol", 0)
    with pytest.raises(ValueError, match=r"task index 2591 out of range for libero_goal \(0..2590\)"):
        _resolve("libero_goal", 2591)
    with pytest.raises(ValueError, match="out of range"):
        _resolve("libero_goal", -1)
    with pytest.raises(ValueError, match="not a LIBERO-Plus task of libero_goal"):
        _resolve("libero_goal", "open_the_top_drawer_light_999")
    assert _resolve("libero_goal", 5).index == 5


def test_make_env_rejects_a_bad_suite_before_building_anything():
    from nowwam.envs.liberoplus import make_liberoplus_env

    with pytest.raises(ValueError, match="did you mean 'libero_goal'"):
        make_liberoplus_env("libero_gaol", 0)


def test_the_cli_reads_the_protocols_suites_and_categories_from_the_benchmark_object():
    from nowwam.eval import __main__ as cli
    from nowwam.eval.benchmarks import LIBERO_PLUS

    assert tuple(LIBERO_PLUS.default_suites) == tuple(LIBEROPLUS_SUITES)
    assert LIBERO_PLUS.category_labels == tuple(CATEGORIES)
    # the CLI keeps no copy of its own (the list was written in five places once)
    assert not hasattr(cli, "_LIBEROPLUS_SUITES") and not hasattr(cli, "_LIBEROPLUS_CATEGORIES")


class _Payload:
    def __reduce__(self):
        import os

        return (os.system, ("echo pwned > /dev/null",))


def test_init_state_files_load_without_arbitrary_code(tmp_path):
    # issue 12 item 4 (the LIBERO-Plus part): init files were read with torch.load(weights_only=False)
    import pickle

    import torch

    from nowwam.envs.liberoplus import _package_root, load_init_states

    real = next((_package_root() / "init_files" / "libero_goal").glob("*.pruned_init"))
    states = load_init_states(real)
    assert states.ndim == 2 and states.shape[0] == 50
    crafted = tmp_path / "evil.pruned_init"
    torch.save(_Payload(), crafted)
    with pytest.raises(pickle.UnpicklingError, match="Weights only load failed"):
        load_init_states(crafted)
