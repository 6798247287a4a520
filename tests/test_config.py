"""Config as frozen groups: --set group.key, the flat names of earlier releases, config.json both
ways, and docs/config.md listing every key."""
import dataclasses
import os
import re

import pytest

from pirem import config
from pirem.config import Config, from_dict, known_keys, with_overrides
from pirem.errors import UserError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_group_keys_set_the_group_and_nothing_else():
    cfg = with_overrides(Config(), ["pia.restarts=4", "replan.restarts=32,8,8", "gp.sparse=false", "seed=3"])
    assert (cfg.pia.restarts, cfg.replan.restarts, cfg.gp.sparse, cfg.seed) == (4, (32, 8, 8), False, 3)
    assert cfg.improve == Config().improve and cfg.pia.iters == Config().pia.iters
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.pia.restarts = 5


def test_a_flat_name_sets_its_group_key_with_one_deprecation_note(capsys):
    cfg = with_overrides(Config(), ["policy_iters=7", "pia_lr=0.1"])
    assert cfg.improve.iters == 7 and cfg.pia.lr == 0.1 and cfg.replan.lr == 0.1   # pia_lr set both
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["note: --set policy_iters is deprecated; write --set improve.iters",
                   "note: --set pia_lr is deprecated; write --set pia.lr"]


@pytest.mark.parametrize("item, message", [
    ("pia.restarts=0", "--set pia.restarts=0: must be at least 1"),
    ("improve.start=worst", "--set improve.start=worst: expected latest or best"),
    ("replan.restarts=8,16,8", "may only shrink"),
    ("replan.iters=1,2", "expected 3 whole numbers"),
    ("gp.nope=1", "--set gp.nope: unknown setting"),
    ("eval.rollouts=x", "--set eval.rollouts=x: expected a number"),
])
def test_a_bad_group_value_is_one_line_naming_the_key(item, message):
    with pytest.raises(UserError, match=re.escape(message)):
        with_overrides(Config(), [item])


def test_config_json_round_trips_grouped_and_reads_a_flat_one():
    cfg = with_overrides(Config(), ["pia.restarts=4", "replan.iters=100,100,200", "improve.start=best"])
    assert from_dict(config.as_dict(cfg)) == cfg
    flat = {"seed": 2, "pia_restarts": 5, "pia_start_std": 0.1, "replan_restarts": [32, 8, 8],
            "policy_iters": 11, "improve_from": "best", "eval_rollouts": 0, "unknown_key": 1}
    old = from_dict(flat)
    assert (old.seed, old.pia.restarts, old.pia.start_std, old.replan.start_std, old.replan.restarts,
            old.improve.iters, old.improve.start, old.eval.rollouts) == (2, 5, 0.1, 0.1, (32, 8, 8), 11, "best", 0)
    with pytest.raises(UserError, match="config.json: setting 'pia.restarts'"):
        from_dict({"pia": {"restarts": "many"}})


def test_every_setting_has_one_row_in_docs_config_md():
    text = open(os.path.join(ROOT, "docs", "config.md")).read()
    rows = re.findall(r"^\| `([a-z_.]+)` \|", text, re.M)
    assert sorted(rows) == sorted(known_keys())


def test_prior_mean_default_and_the_papers_flag(tmp_path):
    """gp.prior_mean is auto by default; a config.json written before the setting existed resumes
    with eq. (7)'s zero mean; --paper is no discovery and the zero mean, and refuses --discover."""
    import subprocess
    import sys

    assert Config().gp.prior_mean == "auto"
    assert from_dict({"seed": 1, "gp": {"steps": 10}}).gp.prior_mean == "zero"
    assert from_dict(config.as_dict(Config())).gp.prior_mean == "auto"
    r = subprocess.run([sys.executable, "-m", "pirem.train", "models/pendulum_wall.xml", "--paper", "--discover",
                        "--out", str(tmp_path / "x")], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "--paper with --discover" in r.stderr and not (tmp_path / "x").exists()
    with pytest.raises(UserError, match="expected auto, zero or linearized"):
        with_overrides(Config(), ["gp.prior_mean=quadratic"])
