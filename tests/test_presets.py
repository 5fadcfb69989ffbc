"""Presets are recipes: each names the preset it starts from, so the chain to every shipped
run goes from a clean tree by `mimicgrasp-train <preset>` alone, one preset after another."""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

import pytest

from mimicgrasp.trainer.config import CHAINS, PRESETS, init_checkpoint, preset_of, teacher_path
from mimicgrasp.trainer.train import check_chain


@pytest.mark.parametrize("name", list(PRESETS))
def test_every_preset_starts_from_a_preset_and_writes_its_own_folder(name: str) -> None:
    cfg = PRESETS[name][1]
    # A later preset finds this one's checkpoint in runs/<name>/: the run is named as its preset.
    assert cfg.name == name
    if cfg.init_from:
        assert cfg.init_from in PRESETS, f"{name} starts from {cfg.init_from!r}, which is no preset"
        assert init_checkpoint(cfg) == Path(cfg.out_dir) / cfg.init_from / "checkpoint.pt"


@pytest.mark.parametrize("name", list(PRESETS))
def test_the_chain_of_every_preset_ends_at_a_run_from_scratch(name: str) -> None:
    seen = [name]
    while PRESETS[seen[-1]][1].init_from:
        seen.append(PRESETS[seen[-1]][1].init_from)
        assert seen.count(seen[-1]) == 1, f"the chain loops: {' <- '.join(seen)}"
    assert PRESETS[seen[-1]][1].init_from == ""


@pytest.mark.parametrize("name", list(PRESETS))
def test_every_preset_is_known_by_its_config_alone(name: str) -> None:
    """No two presets learn with the same config, so a shipped run's config names its preset
    (apart from its run name and where it started from)."""
    cfg = json.loads(json.dumps(asdict(replace(PRESETS[name][1], name="renamed", init_from="x.pt"))))
    assert preset_of(cfg) == name


def test_a_path_still_names_a_checkpoint() -> None:
    cfg = replace(PRESETS["ours"][1], init_from="elsewhere/run/checkpoint.pt")
    assert init_checkpoint(cfg) == Path("elsewhere/run/checkpoint.pt")
    assert init_checkpoint(replace(cfg, init_from="")) is None


@pytest.mark.parametrize("name", list(CHAINS))
def test_every_chain_is_closed_and_its_teachers_exist(name: str) -> None:
    """A chain trains its policy from a clean tree: its stages are presets, the first starts
    from nothing and each other from the one before; every teacher it names is there."""
    check_chain(name)
    for stage in CHAINS[name][1]:
        teacher = PRESETS[stage][1].teacher
        if teacher:
            assert teacher_path(teacher).exists(), f"{stage}: teacher {teacher!r} is missing"


def test_a_chain_that_is_not_closed_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(CHAINS, "broken", ("", ("general", "general-distil")))
    with pytest.raises(ValueError, match="start from"):
        check_chain("broken")
    monkeypatch.setitem(CHAINS, "missing", ("", ("general-distil", "nowhere")))
    with pytest.raises(ValueError, match="not presets"):
        check_chain("missing")
