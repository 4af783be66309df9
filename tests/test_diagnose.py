"""The temporal diagnostics: the rigid bound, the non-rigid share, contact, per-model errors."""

import numpy as np
import pytest

from sn import diagnose
from sn.geometry.rigid import rigid_fits
from sn.geometry.simulate import random_rotation
from sn.tasks.temporal import sequence_statistics, smooth_l1
from sn.config import load_config
from sn.train import train


def test_rigid_fit_recovers_a_rigid_motion_and_not_a_bend(patches):
    V, _ = patches[1]
    rng = np.random.default_rng(0)
    moved = np.stack([V @ random_rotation(rng).T + rng.standard_normal(3) for _ in range(4)])
    np.testing.assert_allclose(rigid_fits(V, moved), moved, atol=1e-10)
    size = np.ptp(V[:, 0])
    bent = moved.copy()
    bent[:, :, 2] += 0.2 * size * np.square((V[:, 0] - V[:, 0].mean()) / size)
    assert np.abs(rigid_fits(V, bent) - bent).max() > 0.002 * size


def test_statistics_of_a_rigid_fall_onto_the_ground(patches):
    """A patch dropped rigidly: no rigid residual and no deformation; extrapolating the input
    frames' velocity beats predicting no motion, but misses the acceleration and the landing."""
    V, _ = patches[0]
    V = V - [0, 0, V[:, 2].min() - 0.3]
    t = 0.02 * np.arange(20)
    drop = np.minimum(0.5 * 9.8 * t * t, 0.3)  # lands at 0.3 m, then rests
    frames = np.stack([V - [0, 0, d] for d in drop], axis=1)  # (n, T, 3) as stored
    stats = sequence_statistics(frames, condition=2, predict=18, frame_time=0.02, gravity=9.8)
    assert stats["rigid"] == pytest.approx(0.0, abs=1e-12)
    assert stats["non_rigid_energy"] == pytest.approx(0.0, abs=1e-12)
    target = frames[:, 2:] - frames[:, 1:2]
    assert stats["zero"] == pytest.approx(smooth_l1(target).sum())
    assert stats["target_energy"] == pytest.approx(np.square(target).sum())
    assert stats["contact_frame"] == int(np.argmax(drop >= 0.3)) == 13
    assert 0 < stats["constant_velocity"] < stats["zero"]


def test_free_falls_against_the_closed_form(patches):
    """A patch released at rest at t = 0, lowest vertex 0.3 m up, falling rigidly and resting on landing.
    patch_fall is that motion exactly; vertex_fall lets every vertex fall on to z = 0 on its own,
    which is max(0, z0 - g t^2 / 2) from the release; neither moves sideways."""
    V, _ = patches[0]
    V = V - [0, 0, V[:, 2].min() - 0.3]
    g, h = 9.8, 0.02
    t = h * np.arange(30)
    drop = np.minimum(0.5 * g * t * t, 0.3)
    frames = np.stack([V - [0, 0, d] for d in drop], axis=1)  # (n, T, 3) as stored
    stats = sequence_statistics(frames, condition=2, predict=28, frame_time=h, gravity=g)
    assert stats["patch_fall"] == pytest.approx(0.0, abs=1e-12)
    each = np.repeat(V[None], 28, 0)
    each[:, :, 2] = np.maximum(0.0, V[None, :, 2] - 0.5 * g * t[2:, None] ** 2)
    future = frames[:, 2:].transpose(1, 0, 2)
    assert stats["vertex_fall"] == pytest.approx(smooth_l1(each - future).sum(), rel=1e-9)
    assert stats["vertex_fall"] > 1e-3


def test_smooth_l1_matches_torch():
    import torch

    x = np.linspace(-3, 3, 61)
    expected = torch.nn.functional.smooth_l1_loss(torch.from_numpy(x), torch.zeros(61), reduction="none").numpy()
    np.testing.assert_allclose(smooth_l1(x), expected, rtol=1e-12)


@pytest.mark.slow  # 10-77 s on 2 cores (a Hydra process or data generation): keeps the default suite under 10 min
def test_report_on_the_smoke_data_with_a_checkpoint(tmp_path, cache_dir, capsys):
    overrides = ["experiment=smoke", f"data.cache_dir={cache_dir}"]
    train(load_config(["model=mlp", "model.depth=2", "model.width=16", *overrides]), tmp_path / "run")
    checkpoint = str(tmp_path / "run" / "checkpoints" / "last.ckpt")
    picture = tmp_path / "frames.png"
    report = diagnose.diagnose(overrides, [checkpoint], str(picture))
    assert report["sequences"] == 8
    assert report["rigid_bound"] < report["constant_velocity"] < report["zero"]
    assert report["rigid_bound"] < report["patch_fall"] < report["zero"] and report["vertex_fall"] < report["zero"]
    from matplotlib.image import imread

    assert imread(picture).shape[:2] == (400, 640)
    assert 0 < report["non_rigid_share"] < 1
    model = report["models"][checkpoint]
    results = __import__("json").loads((tmp_path / "run" / "results.json").read_text())
    assert model["model"] == "mlp" and model["mean"] == pytest.approx(results["test"]["mean"], rel=1e-4)
    diagnose.main([*overrides, "--checkpoint", checkpoint])
    assert "rigid_bound" in capsys.readouterr().out


@pytest.mark.parametrize(
    "arguments, named",
    [
        (["task=classification", "experiment=smoke", "data.holdout=bogus"], "data.holdout='bogus': choose 'subjects'"),
        (["experiment=smoke", "data.nokey=1"], "data.nokey"),
        (["task=classification", "experiment=smoke", "--checkpoint", "X"], "takes no --checkpoint or --figure"),
    ],
    ids=["bad-value", "no-such-key", "classification-checkpoint"],
)
def test_a_user_error_is_one_line_naming_the_key_or_flag(arguments, named, capsys):
    with pytest.raises(SystemExit) as exit:
        diagnose.main(arguments)
    err = capsys.readouterr().err
    assert exit.value.code == 1 and err.startswith("error: ") and named in err and err.count("\n") == 1, err


class _WritesMarker:
    """Unpickling this runs code: it writes a marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_crafted_checkpoint_is_the_one_line_that_the_other_commands_give(tmp_path, capsys):
    import torch

    marker, checkpoint = tmp_path / "ran", tmp_path / "crafted.ckpt"
    torch.save({"state_dict": {}, "payload": _WritesMarker(marker)}, checkpoint)
    with pytest.raises(SystemExit) as exit:
        diagnose.main(["experiment=smoke", "--checkpoint", str(checkpoint)])
    err = capsys.readouterr().err
    assert exit.value.code == 1 and err.count("\n") == 1, err
    assert err.startswith(f"error: {checkpoint} cannot be read as a checkpoint of this project") and not marker.exists()
