"""Entry-point validation (issue 15, item 2): bad configs, names and files fail before any work with one line
naming the entry and its allowed range; the CLI prints that line, not a traceback. ``tests/bad_inputs.py`` runs
~35 bad inputs through the real CLI and tabulates the messages."""
import numpy as np
import pytest

from experiments import cli


@pytest.mark.parametrize("name, item, message", [
    ("tracked_baseline", "reference.v_range=[1.0]", "config entry reference.v_range must be a list of 2 numbers, "
                                                    "got (1.0,)"),
    ("tracked_baseline", "reference.omega_range=[0.5,-0.5]", "config entry reference.omega_range must be [low, high] "
                                                             "with low <= high, got [0.5, -0.5]"),
    ("tracked_baseline", "eta=[0.7,1.0]", "config entry eta must be a list of 3 numbers, got (0.7, 1.0)"),
    ("tracked_baseline", "gains.R=NaN", "config entry gains.R must be a finite number > 0, got nan"),
    ("tracked_baseline", "gains.gamma0=0", "config entry gains.gamma0 must be a finite number > 0, got 0.0"),
    ("tracked_baseline", "gains.k_d=[0.05,-0.1]", "config entry gains.k_d[1] must be a finite number >= 0, got -0.1"),
    ("tracked_baseline", "adaptation.law=kalman", "config entry adaptation.law must be one of ('diagonal', 'full'), "
                                                  "got 'kalman'"),
    ("tracked_baseline", "duration_s=0", "config entry duration_s must be a finite number > 0, got 0.0"),
    ("tracked_baseline", "dt=-0.05", "config entry dt must be a finite number > 0, got -0.05"),
    ("tracked_baseline", "map_shape=[120]", "config entry map_shape must be a list of 2 integers >= 1, got (120,)"),
    ("sim_study", "adaptation.gamma_sign=0", "config entry adaptation.gamma_sign must be -1 or 1, got 0"),
    ("train", "world.eta=[1.0,1.0,Infinity]", "config entry world.eta[2] must be a finite number > 0, got inf"),
    ("sweep", 'controllers=["lqr"]', "controllers: unknown ['lqr']; expected some of ['pd', "),
    ("sweep", "controllers=[]", "controllers is empty: name at least one controller"),
])
def test_bad_config_entries_stop_the_cli_with_one_line(name, item, message):
    with pytest.raises(SystemExit) as e:
        cli.main([name, "--seeds", "2", "--set", item])
    assert str(e.value).startswith(f"python -m experiments {name}: {message}")
    assert "\n" not in str(e.value)


@pytest.mark.slow
def test_every_default_config_and_gain_table_passes_the_checks():
    from experiments import gains
    from experiments.config import check_config

    for exp in cli.EXPERIMENTS.values():
        check_config(exp.load().default_config())
    for name in gains.TABLES:
        check_config(gains.table(name))


def test_usage_errors_are_one_line(capsys):
    for argv in (["sim_stduy"], ["bench", "--only", "nothing"], ["sim_study", "--seeds", "many"]):
        with pytest.raises(SystemExit) as e:
            cli.main(argv)
        assert e.value.code == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("python -m experiments: error: ")


def test_errors_while_running_are_one_line_unless_asked(monkeypatch):
    def bad(*a, **k):
        raise ValueError("driving log 'x.npz' is not a readable log file:\n  truncated")

    monkeypatch.setattr(cli, "run_experiment", bad)
    with pytest.raises(SystemExit) as e:
        cli.main(["tracked_baseline", "--seeds", "2"])
    assert str(e.value) == "python -m experiments tracked_baseline: driving log 'x.npz' is not a readable log file: truncated"
    monkeypatch.setenv("MAGIC_JAX_TRACEBACK", "1")
    with pytest.raises(ValueError, match="not a readable log"):
        cli.main(["tracked_baseline", "--seeds", "2"])


def test_tiny_terrain_photo_and_file_as_checkpoint_are_refused(tmp_path):
    from PIL import Image

    from experiments import harness
    from magic_jax.vision.terrain_images import load_terrain_image

    Image.fromarray(np.zeros((4, 40, 3), np.uint8)).save(tmp_path / "strip.png")
    with pytest.raises(ValueError, match=r"strip\.png' is 40 x 4 pixels; a terrain photo must be at least 16 x 16"):
        load_terrain_image(tmp_path / "strip.png")
    Image.fromarray(np.zeros((16, 16), np.uint8)).save(tmp_path / "grey.png")       # grey, 16 px: accepted
    assert load_terrain_image(tmp_path / "grey.png", (16, 16)).shape == (16, 16, 3)
    (tmp_path / "basis.npz").write_bytes(b"\x80\x04N.")                              # a pickle of None
    with pytest.raises(ValueError, match="is a file, not a checkpoint directory"):
        harness.ensure_basis(str(tmp_path / "basis.npz"), {}, print_fn=lambda *a: pytest.fail("it trained"))
