"""Resumes across versions: a run.json written before a setting existed still resumes; a changed setting does not."""
from __future__ import annotations

from dataclasses import asdict

from bathywarp.core.resume import same_run
from bathywarp.core.settings import CorrectionSettings


def _fp(**kw) -> dict:
    fp = asdict(CorrectionSettings(0.0, 1.34, **kw))
    fp["z_range"] = None
    return fp


def test_a_matcher_setting_the_old_run_lacked_is_not_held_against_it():
    defaults = asdict(CorrectionSettings(0.0, 1.34))
    new = _fp()
    old = _fp()
    old["match"] = {k: v for k, v in old["match"].items() if k != "mask_glint"}   # recorded before glint masking
    old.pop("reorient")                                                           # and before --reorient
    assert same_run(old, new, defaults) == []
    changed = _fp()
    changed["match"] = {**changed["match"], "uniqueness": changed["match"]["uniqueness"] + 5}
    assert same_run(old, changed, defaults) == ["match"]
    assert same_run(old, _fp(reorient="ba"), defaults) == ["reorient"]
    assert same_run(_fp(), _fp(mode="paper"), defaults) == ["mode"]
