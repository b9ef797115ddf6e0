import hashlib
from pathlib import Path

import numpy as np
import pytest

from magic_jax.vision import terrain_images as ti

ASSETS = Path(__file__).resolve().parents[2] / "assets" / "terrain"


@pytest.mark.parametrize("name", ti.GENERATOR_NAMES)
def test_same_seed_same_bytes(name):
    a = ti.generate_terrain(name, seed=3, shape=(96, 128))
    b = ti.generate_terrain(name, seed=3, shape=(96, 128))
    assert a.dtype == np.uint8 and a.shape == (96, 128, 3)
    assert hashlib.sha256(a.tobytes()).digest() == hashlib.sha256(b.tobytes()).digest()
    c = ti.generate_terrain(name, seed=4, shape=(96, 128))
    assert np.mean(a != c) > 0.5  # another seed is another image


def test_terrain_colours_look_like_their_terrain():
    means = {n: ti.generate_terrain(n, 0, (120, 160)).reshape(-1, 3).mean(0) for n in ti.GENERATOR_NAMES}
    r, g, b = means["sand"]
    assert r > g > b and r > 150  # light beige
    r, g, b = means["grass"]
    assert g > r and g > b and g < 120  # dark green
    r, g, b = means["ice"]
    assert b > g > r and b > 200  # pale blue
    # the look-alike is close to sand; the changed ice is visibly different from ice
    assert np.abs(means["sand_lookalike"] - means["sand"]).max() < 8
    assert np.abs(means["ice_changed"] - means["ice"]).max() > 40


def test_textures_differ():
    """Sand and grass are textured, ice is smooth: mean absolute horizontal gradient of luminance."""
    def grad(name):
        lum = ti.generate_terrain(name, 0, (120, 160)).astype(float) @ np.array([0.299, 0.587, 0.114])
        return np.abs(np.diff(lum, axis=1)).mean()
    assert grad("grass") > grad("sand") > grad("ice")


def test_darken_is_uniform():
    img = ti.generate_terrain("sand", 0, (64, 64))
    dark = ti.darken(img, 0.3)
    expected = np.floor(img.astype(np.float64) * 0.3 + 0.5)
    np.testing.assert_array_equal(dark, expected.astype(np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        ti.darken(img.astype(np.float32))
    with pytest.raises(ValueError, match="brightness"):
        ti.darken(img, 1.5)


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown terrain"):
        ti.generate_terrain("mud")
    with pytest.raises(ValueError, match="shape"):
        ti.generate_terrain("sand", 0, (8, 8))
    with pytest.raises(ValueError, match="seed"):
        ti.generate_terrain("sand", -1)


def test_crossing_sequence_goes_from_one_terrain_to_the_other():
    seq, masks = ti.crossing_sequence("sand", "grass", n_images=5, image_shape=(64, 96), step=64, band=200)
    assert seq.shape == (5, 64, 96, 3) and seq.dtype == np.uint8 and masks.shape == (5, 64, 96)
    share = masks.mean(axis=(1, 2))
    assert share[0] < 0.05 and share[-1] > 0.95 and np.all(np.diff(share) > 0)
    green_excess = seq[..., 1].astype(float).mean(axis=(1, 2)) - seq[..., 0].astype(float).mean(axis=(1, 2))
    assert green_excess[0] < 0 < green_excess[-1]  # sand is red-ish, grass green
    # the mask says where the second terrain is: green pixels where the mask is 1
    frame, m = seq[2].astype(float), masks[2]
    assert (frame[..., 1] - frame[..., 0])[m == 1].mean() > 0 > (frame[..., 1] - frame[..., 0])[m == 0].mean()


def _read_png(path):
    from PIL import Image
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


@pytest.mark.parametrize("stem", ["sand", "grass", "ice", "sand_night", "ice_changed"])
def test_committed_assets_match_the_generator(stem):
    path = ASSETS / f"{stem}.png"
    assert path.is_file(), f"{path} missing: run python -m experiments.make_terrains"
    assert path.stat().st_size < 2_000_000
    name, night = (stem[:-6], True) if stem.endswith("_night") else (stem, False)
    expected = ti.generate_terrain(name, 0)
    if night:
        expected = ti.darken(expected)
    np.testing.assert_array_equal(_read_png(path), expected)


@pytest.mark.parametrize("name", ti.GROUND_NAMES)
def test_mjx_grounds_come_from_this_generator(name):
    """Concrete, flagstone and gravel (the MJX scenes' grounds) are drawn here too, in their own colours."""
    img = ti.generate_terrain(name, 0, (96, 128))
    r, g, b = img.reshape(-1, 3).mean(0)
    assert r >= g >= b and 80 < r < 180                           # greys and browns
    assert ti.terrain_image(name, 0, (96, 128)).dtype == np.float32


def _write_image(path, rgb, **kwargs):
    import matplotlib.image

    matplotlib.image.imsave(path, rgb, **kwargs)
    return path


def test_image_file_round_trip_at_another_size(tmp_path):
    """A PNG of any size loads as uint8 RGB at the requested tile size; a constant colour stays constant."""
    const = np.broadcast_to(np.array([200, 120, 40], np.uint8), (37, 53, 3))
    path = _write_image(tmp_path / "mud.png", const)
    for shape in [(96, 128), (480, 640), (20, 16)]:                 # shrink, enlarge, other aspect ratio
        img = ti.load_terrain_image(path, shape)
        assert img.shape == (*shape, 3) and img.dtype == np.uint8
        np.testing.assert_array_equal(img, np.broadcast_to(const[0, 0], img.shape))
    # wherever a terrain image name is accepted: generate_terrain, terrain_image (night too), crossings
    np.testing.assert_array_equal(ti.generate_terrain(str(path), 0, (96, 128)), ti.load_terrain_image(path, (96, 128)))
    f = ti.terrain_image(str(path), shape=(64, 64), night=True)
    assert f.dtype == np.float32 and 0.0 <= f.min() <= f.max() <= 1.0
    np.testing.assert_allclose(f[0, 0], np.floor(const[0, 0] * ti.NIGHT_BRIGHTNESS + 0.5) / 255.0, atol=1e-7)
    canvas, _ = ti.crossing_canvas("sand", str(path), (64, 96), band=40)
    np.testing.assert_array_equal(canvas[:, -1], np.broadcast_to(const[0, 0], (64, 3)))
    from PIL import Image

    Image.fromarray(np.full((24, 24), 257 * 100, np.uint16)).save(tmp_path / "grey16.png")  # 16-bit grey
    np.testing.assert_array_equal(ti.load_terrain_image(tmp_path / "grey16.png", (16, 16)), 100)


def test_image_file_keeps_its_content_cropped_not_stretched(tmp_path):
    """A wide photo is centre-cropped to the tile's aspect: left/right halves keep their colours, in order."""
    rgb = np.zeros((40, 160, 3), np.uint8)
    rgb[:, :80] = (255, 0, 0)
    rgb[:, 80:] = (0, 0, 255)
    img = ti.load_terrain_image(_write_image(tmp_path / "two.PNG", rgb), (20, 20)).astype(int)
    assert img[:, :8, 0].min() == 255 and img[:, -8:, 2].min() == 255   # red left, blue right after the crop
    grad = np.linspace(0.0, 1.0, 64)[None, :, None] * np.ones((64, 1, 3))  # a ramp keeps its range and order
    ramp = ti.load_terrain_image(_write_image(tmp_path / "ramp.jpg", grad), (32, 32)).astype(int)
    assert ramp.min() >= 0 and ramp.max() <= 255 and ramp[:, -1].mean() - ramp[:, 0].mean() > 200
    assert np.all(np.diff(ramp[16].mean(-1)) >= -3)                       # JPEG: monotone up to its noise


def test_bad_image_files_raise(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        ti.load_terrain_image(tmp_path / "missing.png")
    with pytest.raises(ValueError, match="not found"):
        ti.generate_terrain(str(tmp_path / "missing.jpeg"))
    (tmp_path / "junk.png").write_bytes(b"this is not a PNG")
    with pytest.raises(ValueError, match="cannot read"):
        ti.load_terrain_image(tmp_path / "junk.png")
    (tmp_path / "photo.bmp").write_bytes(b"BM")
    with pytest.raises(ValueError, match="must end in"):
        ti.load_terrain_image(tmp_path / "photo.bmp")
    with pytest.raises(ValueError, match="unknown terrain"):        # not a generator name, not an image file
        ti.generate_terrain(str(tmp_path / "photo.bmp"))
    with pytest.raises(ValueError, match="shape"):
        ti.load_terrain_image(_write_image(tmp_path / "ok.png", np.zeros((4, 4, 3), np.uint8)), (8, 8))
