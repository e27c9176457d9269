"""Photographs as they come: every common mode, EXIF orientation, and bad files."""

import zlib

import numpy as np
import pytest
from PIL import Image

from d3dmm.io.image_io import read_image


def _photo():
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (40, 60, 3), dtype=np.uint8)


@pytest.mark.parametrize("mode, suffix, shape", [
    ("L", ".png", (40, 60)), ("RGB", ".jpg", (40, 60, 3)), ("RGBA", ".png", (40, 60, 3)), ("P", ".png", (40, 60, 3)),
    ("CMYK", ".jpg", (40, 60, 3)), ("I;16", ".png", (40, 60)), ("LA", ".png", (40, 60)), ("1", ".png", (40, 60)),
])
def test_modes_become_grey_or_rgb_uint8(tmp_path, mode, suffix, shape):
    rgb = Image.fromarray(_photo())
    if mode == "I;16":
        im = Image.fromarray((np.asarray(rgb.convert("L")).astype(np.uint16) * 257))
    else:
        im = rgb.convert(mode)
    path = tmp_path / f"photo{suffix}"
    im.save(path)
    image = read_image(path)
    assert image.dtype == np.uint8 and image.shape == shape
    if mode == "RGBA":
        np.testing.assert_array_equal(image, _photo())  # the colour under the alpha is kept
    if mode == "I;16":
        np.testing.assert_allclose(image, np.asarray(rgb.convert("L")), atol=1)  # 16 bits scaled to 8


def test_exif_orientation_is_respected(tmp_path):
    im = Image.fromarray(_photo())
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 CW to view"
    im.save(tmp_path / "phone.jpg", exif=exif)
    image = read_image(tmp_path / "phone.jpg")
    assert image.shape == (60, 40, 3)


def _png_declaring(path, width, height):
    Image.new("L", (8, 8)).save(path)
    data = bytearray(path.read_bytes())
    # IHDR: length(4) type(4) width(4) height(4) ... crc(4), right after the 8-byte signature.
    data[16:20], data[20:24] = width.to_bytes(4, "big"), height.to_bytes(4, "big")
    data[29:33] = zlib.crc32(bytes(data[12:29])).to_bytes(4, "big")
    path.write_bytes(bytes(data))


def test_bad_files_are_clear_errors(tmp_path):
    _png_declaring(tmp_path / "huge.png", 20000, 20000)
    with pytest.raises(ValueError, match=r"huge.png: 20000x20000 px exceeds the limit of 100000000 pixels"):
        read_image(tmp_path / "huge.png")
    with pytest.raises(ValueError, match=r"huge.png: 20000x20000 px exceeds the limit of 1000 pixels"):
        read_image(tmp_path / "huge.png", max_pixels=1000)
    Image.new("RGB", (1, 1)).save(tmp_path / "dot.png")
    with pytest.raises(ValueError, match=r"dot.png: image too small \(1x1 px; at least 8x8\)"):
        read_image(tmp_path / "dot.png")
    Image.fromarray(_photo()).save(tmp_path / "full.jpg")
    (tmp_path / "cut.jpg").write_bytes((tmp_path / "full.jpg").read_bytes()[:300])
    with pytest.raises(ValueError, match=r"cut.jpg: not a readable image"):
        read_image(tmp_path / "cut.jpg")
    (tmp_path / "notes.jpg").write_text("not a picture")
    with pytest.raises(ValueError, match=r"notes.jpg: not a readable image"):
        read_image(tmp_path / "notes.jpg")
    with pytest.raises(ValueError, match=r"gone.png: not a readable image \(no such file\)"):
        read_image(tmp_path / "gone.png")


def test_fit_checks_photo_headers_before_loading_a_fitter(tmp_path, capsys):
    from d3dmm.cli.main import main

    _png_declaring(tmp_path / "huge.png", 20000, 20000)
    (tmp_path / "notes.jpg").write_text("not a picture")
    code = main(["fit", str(tmp_path / "huge.png"), str(tmp_path / "notes.jpg"), "--fitter",
                 str(tmp_path / "no_such_fitter.npz"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 1
    assert "huge.png: error: " in err and "exceeds the limit of 100000000 pixels" in err
    assert "notes.jpg: error: " in err and "not a readable image" in err
    assert "no_such_fitter" not in err  # no fitter was loaded for files that cannot be fitted
