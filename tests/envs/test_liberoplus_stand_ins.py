"""Flagged stand-ins for the LIBERO-Plus files PyPI lacks: generated in a cache, real files linked and winning."""
import json
import os

import pytest

pytest.importorskip("liberoplus")

from nowwam.envs.liberoplus import configure_liberoplus_assets, liberoplus_protocol, missing_assets, runnable_tasks  # noqa: E402
from nowwam.envs.liberoplus.stand_ins import MANIFEST, STAND_IN_MARK, stand_in_asset_root, stand_in_files  # noqa: E402


def _missing_task(category):
    tasks = liberoplus_protocol(["libero_goal"], [category])[:60]
    _, missing = runnable_tasks(tasks)
    return next(t for t in tasks if t.name in missing)


@pytest.fixture(scope="module")
def three():
    return [_missing_task(c) for c in ("light", "background", "layout")]


def test_every_category_becomes_buildable_on_flagged_stand_ins(three, tmp_path):
    real = configure_liberoplus_assets()
    overlay = stand_in_asset_root(three, cache=tmp_path)
    assert tmp_path in overlay.parents  # in the cache, never in site-packages
    made = json.loads((overlay / MANIFEST).read_text())
    kinds = set(made.values())
    assert {"light scene", "background scene", "primitive object"} <= kinds
    for rel in made:
        path = overlay / rel
        assert not path.is_symlink() and path.is_file()
        if rel.endswith(".xml"):
            assert STAND_IN_MARK in path.read_text().splitlines()[0]
        assert not (real / rel).exists()  # only what the real tree lacks
    for task in three:
        assert missing_assets(task, overlay) == []
        assert stand_in_files(task, real)  # the record says which files were stood in for
    # every real entry is a link into the real tree
    assert all((overlay / e.name).is_symlink() or (overlay / e.name).is_dir() for e in real.iterdir())
    light = overlay / next(r for r, k in made.items() if k == "light scene")
    assert "<light" in light.read_text()


def test_the_real_file_wins(three, tmp_path):
    real = configure_liberoplus_assets()
    overlay = stand_in_asset_root(three[:1], cache=tmp_path)
    # pretend an earlier run stood in for a file that the real tree has (e.g. assets.zip installed since)
    rel = "scenes/libero_tabletop_base_style.xml"
    target = overlay / rel
    assert (real / rel).is_file()
    made = json.loads((overlay / MANIFEST).read_text())
    made[rel] = "light scene"
    (overlay / MANIFEST).write_text(json.dumps(made))
    if target.is_symlink():
        target.unlink()
    target.write_text("<!-- stale stand-in -->")
    stand_in_asset_root(three[:1], cache=tmp_path)
    assert target.is_symlink() and os.path.realpath(target) == os.path.realpath(real / rel)
    assert rel not in json.loads((overlay / MANIFEST).read_text())


def test_a_link_planted_in_the_cache_is_not_written_through(three, tmp_path):
    import hashlib

    real = configure_liberoplus_assets()
    overlay = tmp_path / "cache" / hashlib.sha1(str(real).encode()).hexdigest()[:12] / "assets"
    overlay.mkdir(parents=True)
    victim = tmp_path / "victim"
    victim.mkdir()
    (overlay / "scenes").symlink_to(victim, target_is_directory=True)  # someone else's folder
    (overlay / "new_objects").symlink_to(victim, target_is_directory=True)
    built = stand_in_asset_root(three, cache=tmp_path / "cache")
    assert built == overlay and list(victim.iterdir()) == []
    assert os.path.realpath(built / "new_objects") != str(victim) and os.path.realpath(built / "scenes") != str(victim)
    assert missing_assets(three[0], built) == []


def test_never_inside_the_installed_package(three):
    from nowwam.envs.liberoplus.tasks import _package_root

    with pytest.raises(ValueError, match="installed package"):
        stand_in_asset_root(three[:1], cache=_package_root() / "stand_ins_here")
    assert not (_package_root() / "stand_ins_here").exists()
