"""utils.image: which files are images (one set for every step), network input size rule."""
import cv2
import numpy as np
import pytest

from casp_hloc.train import data as train_data
from casp_hloc.utils import pixels
from casp_hloc.utils.image import (IMAGE_EXTENSIONS, MIN_NETWORK_SIDE, fits_network, is_image_file,
                                   list_images, network_size, read_image, write_image)


def test_write_image_rgb_bgr_and_bad_extension(tmp_path):
    rgb = np.zeros((8, 10, 3), np.uint8)
    rgb[..., 0] = 200  # red
    write_image(tmp_path / "sub" / "a.png", rgb, rgb=True)
    write_image(tmp_path / "b.png", rgb)  # taken as BGR: blue
    assert (read_image(tmp_path / "sub" / "a.png") == rgb).all()
    assert (read_image(tmp_path / "b.png") == rgb[..., ::-1]).all()
    assert not list(tmp_path.glob("**/*tmp*"))
    with pytest.raises(OSError, match="Could not write image"):
        write_image(tmp_path / "c.unknown", rgb)


def test_list_images_recursive_sorted_case_insensitive(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "dir.jpg").mkdir()  # a folder named like an image is not an image
    for name in ["b.PGM", "a.png", "sub/c.JPG", "notes.txt", "d.webp"]:
        (tmp_path / name).write_bytes(b"x")
    assert list_images(tmp_path) == ["a.png", "b.PGM", "d.webp", "sub/c.JPG"]
    assert is_image_file("x.TIFF") and not is_image_file("x.txt") and not is_image_file("jpg")


def test_training_discovers_the_same_image_files(tmp_path):
    for ext in IMAGE_EXTENSIONS + (".txt",):
        (tmp_path / f"im{ext}").write_bytes(b"x")
    found = {p.name for p in train_data._list_images(tmp_path)}
    assert found == set(list_images(tmp_path))
    assert "im.pgm" in found and "im.txt" not in found


def test_fits_network_bounds():
    assert fits_network((MIN_NETWORK_SIDE, 640), 640)
    assert not fits_network((MIN_NETWORK_SIDE - 32, 640), 640)
    assert not fits_network((64, 672), 640)
    assert network_size(1000, 500, 640) == (640, 320)
    assert network_size(100, 70, None) == (96, 64)


@pytest.mark.parametrize("sx,sy", [(0.5, 0.25), (1.0, 1.0), (640 / 1003, 480 / 751)])
def test_scaling_matrix_is_the_resize_rule(sx, sy):
    xy = np.array([[0.0, 0.0], [-0.5, -0.5], [10.25, 3.5]])
    h = pixels.scaling_matrix(sx, sy) @ np.c_[xy, np.ones(len(xy))].T
    np.testing.assert_allclose(h[:2].T, pixels.original_to_resized(xy, 1 / np.array([sx, sy])),
                               atol=1e-12)
    k = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    np.testing.assert_array_equal((pixels.colmap_to_hloc_matrix() @ k)[:2, 2], [319.5, 239.5])


def test_a_fifo_is_refused_as_an_image(tmp_path):
    """#24 item 11: a FIFO named like an image blocked the decoder forever."""
    import os

    from casp_hloc.utils.image import read_image

    os.mkfifo(tmp_path / "a.jpg")
    with pytest.raises(ValueError, match="not a regular file.*a.jpg"):
        read_image(tmp_path / "a.jpg")


def _textured_jpeg(path):
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur((rng.random((240, 320, 3)) * 255).astype(np.uint8), (0, 0), 1.5)
    assert cv2.imwrite(str(path), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return bytearray(path.read_bytes())


def test_damaged_jpeg_data_is_refused(tmp_path):
    """#24 item 12: a JPEG with a zeroed block, or truncated and closed by an appended end
    marker, decoded without an error (libjpeg only warns)."""
    from casp_hloc.utils.image import read_image

    data = _textured_jpeg(tmp_path / "ok.jpg")
    assert read_image(tmp_path / "ok.jpg").shape == (240, 320, 3)
    zeroed = bytearray(data)
    zeroed[len(data) // 2:len(data) // 2 + 512] = bytes(512)
    (tmp_path / "zeroed.jpg").write_bytes(zeroed)
    (tmp_path / "cut.jpg").write_bytes(data[:len(data) // 2] + b"\xff\xd9")
    for name in ("zeroed.jpg", "cut.jpg"):
        with pytest.raises(ValueError, match=rf"damaged JPEG data, libjpeg: 'Corrupt JPEG.*{name}"):
            read_image(tmp_path / name)


def test_other_stderr_text_passes_through_the_jpeg_check(capfd):
    import os

    from casp_hloc.utils.image import libjpeg_messages

    with libjpeg_messages() as found:
        os.write(2, b"Corrupt JPEG data: 3 extraneous bytes before marker 0xd9\nhello\n")
    assert found == ["Corrupt JPEG data: 3 extraneous bytes before marker 0xd9"]
    assert capfd.readouterr().err == "hello\n"
