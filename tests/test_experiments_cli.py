"""The one experiment CLI (`python -m experiments NAME`): seeds, --set overrides, errors before any work."""
import pytest

from experiments import cli
from experiments.cli import apply_overrides, parse_seeds


def test_seeds_count_and_list():
    assert parse_seeds(3) == [0, 1, 2]
    assert parse_seeds(40, "5, 7,11") == [5, 7, 11]     # the list wins over the count
    assert parse_seeds(40, "40-42, 7") == [40, 41, 42, 7]   # inclusive ranges: make eval SEED_LIST=40-79


@pytest.mark.parametrize("seeds, seed_list, match", [
    (0, None, "--seeds must be in"),
    (-2, None, "--seeds must be in"),
    (40, "1,x", "comma-separated integers"),
    (40, " , ", "holds no seeds"),
    (40, "3,-1", r"\[0, 2\*\*32\)"),
    (40, "0,4294967296", r"\[0, 2\*\*32\)"),
    (40, "2,2", "repeats"),
    (40, "2,1-3", "repeats"),
    (40, "5-3", "is empty"),
    (40, "1-2-3", "ranges a-b"),
])
def test_bad_seeds_raise_value_error(seeds, seed_list, match):
    with pytest.raises(ValueError, match=match):
        parse_seeds(seeds, seed_list)


def test_bad_seeds_end_the_program_with_a_message_not_a_traceback():
    with pytest.raises(SystemExit, match=r"--seeds must be in \[1, 2\*\*32\], got 0"):
        cli.main(["tracked_baseline", "--seeds", "0"])


def test_set_replaces_nested_entries_and_checks_keys_and_types():
    cfg = {"gains": {"R": 0.1, "k_d": [0.05, 0.1]}, "steps": 10, "chunk_s": 60.0, "name": "a", "flag": False}
    out = apply_overrides(cfg, ["gains.R=1", "gains.k_d=[0.5, 1.6]", "steps=20", "chunk_s=null", "name=b",
                                "flag=true"])
    assert out == {"gains": {"R": 1, "k_d": [0.5, 1.6]}, "steps": 20, "chunk_s": None, "name": "b", "flag": True}
    assert cfg["gains"]["R"] == 0.1                      # the default is not modified
    for bad, match in (("gains.Rr=1", "has no entry 'Rr'"), ("gains.R.x=1", "has no entry 'x'"),
                       ("steps=1.5", "expected a int"), ("gains.k_d=fast", "expected a list"),
                       ("flag=1", "expected a bool"), ("steps", "key=value")):
        with pytest.raises(ValueError, match=match):
            apply_overrides(cfg, [bad])


def test_cli_rejects_bad_overrides_before_any_work(capsys):
    with pytest.raises(SystemExit, match="has no entry 'bogus'"):
        cli.main(["train", "--set", "train.bogus=1"])
    with pytest.raises(SystemExit, match="steps must be a positive integer"):
        cli.main(["train", "--set", "train.steps=0"])
    with pytest.raises(SystemExit, match="no experiment of eval has this entry"):
        cli.main(["eval", "--set", "nothing.here=1"])
    with pytest.raises(SystemExit):
        cli.main(["no_such_experiment"])
    assert "unknown NAME" in capsys.readouterr().err


def test_show_config_and_list(capsys):
    assert cli.main(["sim_study", "--set", "gains.R=1.0", "--show-config"]) == 0
    assert '"R": 1.0' in capsys.readouterr().out
    assert cli.main(["list"]) == 0
    listing = capsys.readouterr().out
    assert all(name in listing for name in (*cli.EXPERIMENTS, *cli.GROUPS, "bench"))


def test_configs_are_typed_frozen_and_round_trip():
    import dataclasses

    from experiments import mjx_degradation, sim_study, train
    for module in (sim_study, train, mjx_degradation):
        cfg = module.default_config()
        with pytest.raises(dataclasses.FrozenInstanceError):
            cfg.gains = None                              # a run cannot change its config
        assert type(cfg).from_dict(cfg.to_dict()) == cfg
    cfg = sim_study.default_config()
    assert cfg["gains"]["R"] == cfg.gains.R == 0.1 and cfg.gains.k_d == (0.05, 0.1)   # tab:control_coeffs_sim
    with pytest.raises(ValueError, match="config entry gains.R must be float"):
        type(cfg).from_dict(dict(cfg.to_dict(), gains=dict(cfg.gains.to_dict(), R="big")))
    with pytest.raises(ValueError, match=r"unknown config entries \['world.bogus'\]"):
        type(cfg).from_dict(dict(cfg.to_dict(), world={"bogus": 1}))
    with pytest.raises(SystemExit, match="mjx_slopes.*u_limits must be tuple or null, got 3"):
        cli.main(["mjx_slopes", "--set", "u_limits=3"])


@pytest.mark.parametrize("value", ["0", "off", ""])
def test_the_compilation_cache_can_be_turned_off(monkeypatch, value):
    import jax

    monkeypatch.setenv("MAGIC_JAX_COMPILATION_CACHE", value)
    kept = jax.config.jax_compilation_cache_dir     # the test run's own cache (tests/conftest.py), put back after
    jax.config.update("jax_compilation_cache_dir", None)
    try:
        assert cli.enable_compilation_cache() is None and not jax.config.jax_compilation_cache_dir
    finally:
        jax.config.update("jax_compilation_cache_dir", kept)
