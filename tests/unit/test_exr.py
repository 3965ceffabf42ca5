"""Image I/O: EXR round trips, foreign EXR files, errors, atomic writes, previews."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import OpenEXR
import pytest

from mcrender.io import exr
from mcrender.io.exr import ImageError, read_exr, write_exr
from mcrender.io.images import preview_srgb8, srgb_encode, write_png_preview

H, W = 5, 7


def _image(seed: int = 0, scale: float = 1.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (scale * rng.standard_normal((H, W, 3))).astype(np.float32)


def _bits(array: np.ndarray) -> np.ndarray:
    """float32 bit patterns, so -0.0 and 0.0 or differing NaNs count as different."""
    assert array.dtype == np.float32
    return array.view(np.uint32)


def _write_foreign(path, channels: dict, header: dict | None = None) -> None:
    """A file written the way another renderer would, straight through OpenEXR."""
    OpenEXR.File(header or {}, channels).write(str(path))


# --- Round trips ------------------------------------------------------------------


ATTRIBUTES = {
    "spp": 1024,
    "seed": 2**40 + 3,  # a native EXR int attribute would wrap this to 3
    "rr_threshold": 0.1,  # a native EXR float attribute would round it to float32
    "tiny": 5e-324,
    "negative": -17,
    "name": "path tracer ✓ ünïcode",
    "empty": "",
    "nee": True,
    "reference": None,
    "depths": [1, 2, 3],
    "estimator": {"name": "path", "options": {"mis": "balance", "q": 0.75}},
    "version": "0.1.0",
}


def test_round_trip_is_bit_exact_with_all_channels_and_attributes(tmp_path):
    rgb = _image(0, scale=1e3)
    rgb[0, 0] = [0.0, -0.0, np.float32(1e-45)]  # signed zero, float32 subnormal
    rgb[0, 1] = [np.finfo(np.float32).max, np.finfo(np.float32).tiny, -3.5]
    variance = np.abs(_image(1))
    stderr = np.sqrt(variance / 1024).astype(np.float32)
    depth = np.abs(_image(2)[..., 0])
    ids = np.arange(H * W, dtype=np.int64).reshape(H, W) * 1000
    path = tmp_path / "image.exr"
    write_exr(
        path,
        rgb,
        variance=variance,
        stderr=stderr,
        extra={"depth": depth, "albedo.R": depth, "object_id": ids},
        attributes=ATTRIBUTES,
    )
    image = read_exr(path)
    assert image.rgb.dtype == np.float32 and image.rgb.shape == (H, W, 3)
    np.testing.assert_array_equal(_bits(image.rgb), _bits(rgb))
    np.testing.assert_array_equal(_bits(image.variance), _bits(variance))
    np.testing.assert_array_equal(_bits(image.stderr), _bits(stderr))
    assert set(image.channels) == {"depth", "albedo.R", "object_id"}
    np.testing.assert_array_equal(_bits(image.channels["depth"]), _bits(depth))
    assert image.channels["object_id"].dtype == np.uint32
    np.testing.assert_array_equal(image.channels["object_id"], ids)
    assert image.attributes == ATTRIBUTES
    assert type(image.attributes["spp"]) is int
    assert type(image.attributes["nee"]) is bool
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left


def test_optional_parts_absent(tmp_path):
    path = tmp_path / "plain.exr"
    write_exr(path, _image())
    image = read_exr(path)
    assert image.variance is None and image.stderr is None
    assert image.channels == {} and image.attributes == {}


def test_inputs_are_converted_float64_jax_like_and_strided(tmp_path):
    path = tmp_path / "converted.exr"
    rgb64 = _image().astype(np.float64)
    strided = np.asfortranarray(rgb64)[:, ::-1]  # non-contiguous view
    attributes = {"spp": np.int64(64), "albedo": np.float64(0.5), "mask": np.ones(2)}
    write_exr(path, strided, attributes=attributes)
    image = read_exr(path)
    np.testing.assert_array_equal(image.rgb, strided.astype(np.float32))
    assert image.attributes == {"spp": 64, "albedo": 0.5, "mask": [1.0, 1.0]}


def test_attributes_are_mirrored_natively_for_other_tools(tmp_path):
    path = tmp_path / "mirrored.exr"
    write_exr(path, _image(), attributes=ATTRIBUTES)
    header = OpenEXR.File(str(path), header_only=True).header()
    assert header["mcrender.spp"] == 1024
    assert header["mcrender.name"] == ATTRIBUTES["name"]
    assert header["mcrender.estimator.options.mis"] == "balance"
    assert header["mcrender.rr_threshold"] == pytest.approx(0.1, rel=1e-7)
    assert "mcrender.seed" not in header  # does not fit a 32-bit EXR int
    assert "mcrender.depths" not in header  # only scalars are mirrored


def test_overwrite_replaces_file(tmp_path):
    path = tmp_path / "image.exr"
    write_exr(path, _image(0))
    write_exr(path, _image(1), attributes={"spp": 2})
    image = read_exr(path)
    np.testing.assert_array_equal(image.rgb, _image(1))
    assert image.attributes == {"spp": 2}
    assert list(tmp_path.iterdir()) == [path]


# --- Files from other renderers ----------------------------------------------------


def test_reads_half_rgba_written_by_openexr(tmp_path):
    path = tmp_path / "foreign.exr"
    rgba = np.random.default_rng(3).random((H, W, 4)).astype(np.float16)
    channels = {c: rgba[..., i].copy() for i, c in enumerate("RGBA")}
    _write_foreign(path, channels, {"owner": "another renderer", "spp": 16})
    image = read_exr(path)
    assert image.rgb.shape == (H, W, 3) and image.rgb.dtype == np.float32
    np.testing.assert_array_equal(image.rgb, rgba[..., :3].astype(np.float32))
    assert set(image.channels) == {"A"}
    np.testing.assert_array_equal(image.channels["A"], rgba[..., 3])
    assert image.channels["A"].dtype == np.float32
    assert image.variance is None and image.stderr is None
    assert image.attributes["owner"] == "another renderer"
    assert image.attributes["spp"] == 16
    assert "channels" not in image.attributes


def test_reads_interleaved_rgb_file(tmp_path):
    path = tmp_path / "rgb.exr"
    rgb = _image()
    _write_foreign(path, {"RGB": rgb})
    np.testing.assert_array_equal(read_exr(path).rgb, rgb)


@pytest.mark.parametrize("layer", ["default", "ViewLayer.Combined"])
def test_reads_rgb_inside_a_layer(tmp_path, layer):
    path = tmp_path / "layered.exr"
    rgb = _image().astype(np.float16)
    channels = {f"{layer}.{c}": rgb[..., i].copy() for i, c in enumerate("RGB")}
    channels[f"{layer}.A"] = np.ones((H, W), np.float16)
    channels["Z"] = np.zeros((H, W), np.float32)
    _write_foreign(path, channels)
    image = read_exr(path)
    np.testing.assert_array_equal(image.rgb, rgb.astype(np.float32))
    assert set(image.channels) == {f"{layer}.A", "Z"}


def test_several_layers_need_an_explicit_choice(tmp_path):
    path = tmp_path / "aovs.exr"
    channels = {}
    for k, layer in enumerate(("albedo", "normal")):
        for i, c in enumerate("RGB"):
            channels[f"{layer}.{c}"] = np.full((H, W), 10 * k + i, np.float32)
    _write_foreign(path, channels)
    with pytest.raises(ImageError, match="layer="):
        read_exr(path)
    image = read_exr(path, layer="normal")
    np.testing.assert_array_equal(image.rgb[0, 0], [10, 11, 12])
    assert set(image.channels) == {"albedo.R", "albedo.G", "albedo.B"}
    with pytest.raises(ImageError, match="missing.R/G/B"):
        read_exr(path, layer="missing")


def test_root_rgb_wins_over_layers_and_statistics_are_not_the_image(tmp_path):
    path = tmp_path / "image.exr"
    write_exr(
        path,
        _image(0),
        variance=np.abs(_image(1)),
        extra={f"albedo.{c}": np.ones((H, W)) for c in "RGB"},
    )
    np.testing.assert_array_equal(read_exr(path).rgb, _image(0))
    only_stats = tmp_path / "stats.exr"
    _write_foreign(only_stats, {f"variance.{c}": np.ones((H, W), "f") for c in "RGB"})
    with pytest.raises(ImageError, match="no RGB channels"):
        read_exr(only_stats)


def test_reads_first_part_with_rgb_in_multipart_file(tmp_path):
    path = tmp_path / "multipart.exr"
    rgb = _image()
    depth = OpenEXR.Part({}, {"Z": np.zeros((H, W), np.float32)}, "depth")
    beauty = OpenEXR.Part(
        {}, {c: rgb[..., i].copy() for i, c in enumerate("RGB")}, "beauty"
    )
    OpenEXR.File([depth, beauty]).write(str(path))
    np.testing.assert_array_equal(read_exr(path).rgb, rgb)


# --- Read errors ------------------------------------------------------------------


def test_missing_file(tmp_path):
    path = tmp_path / "nothing.exr"
    with pytest.raises(ImageError, match="no such file") as info:
        read_exr(path)
    assert str(path) in str(info.value)
    assert isinstance(info.value, ValueError)


def test_directory_is_not_an_image(tmp_path):
    with pytest.raises(ImageError, match="not a regular file"):
        read_exr(tmp_path)


def test_garbage_file(tmp_path):
    path = tmp_path / "garbage.exr"
    path.write_bytes(b"this is not an EXR image at all\n" * 10)
    with pytest.raises(ImageError, match="not an OpenEXR file") as info:
        read_exr(path)
    assert str(path) in str(info.value)


def test_truncated_file(tmp_path):
    path = tmp_path / "truncated.exr"
    write_exr(path, _image())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageError, match="truncated.exr"):
        read_exr(path)


def test_file_without_rgb(tmp_path):
    path = tmp_path / "depth.exr"
    _write_foreign(path, {"Z": np.zeros((H, W), np.float32), "G": np.ones((H, W), "f")})
    with pytest.raises(ImageError, match="no RGB channels") as info:
        read_exr(path)
    assert "'Z'" in str(info.value) and str(path) in str(info.value)


def test_malformed_attribute(tmp_path):
    path = tmp_path / "bad_json.exr"
    rgb = _image()
    _write_foreign(path, {"RGB": rgb}, {"mcrender": "{not json"})
    with pytest.raises(ImageError, match="malformed"):
        read_exr(path)


# --- Write validation and atomicity ------------------------------------------------


def _nan_rgb():
    rgb = _image()
    rgb[2, 3, 1] = np.nan
    return rgb


BAD_WRITES = {
    "rgb 2-D": ({"rgb": np.zeros((H, W))}, "shape"),
    "rgb 4 channels": ({"rgb": np.zeros((H, W, 4))}, "shape"),
    "rgb empty": ({"rgb": np.zeros((0, W, 3))}, "shape"),
    "rgb complex": ({"rgb": np.zeros((H, W, 3), complex)}, "dtype"),
    "rgb NaN": ({"rgb": _nan_rgb()}, r"non-finite.*\(2, 3, 1\)"),
    "rgb overflows float32": ({"rgb": np.full((H, W, 3), 1e39)}, "non-finite"),
    "variance shape": ({"variance": np.zeros((H, W + 1, 3))}, "variance"),
    "variance negative": ({"variance": -np.ones((H, W, 3))}, ">= 0"),
    "stderr inf": ({"stderr": np.full((H, W, 3), np.inf)}, "stderr"),
    "extra shape": ({"extra": {"depth": np.zeros((H, W, 1))}}, "depth"),
    "extra NaN": ({"extra": {"depth": np.full((H, W), np.nan)}}, "non-finite"),
    "extra negative int": ({"extra": {"id": -np.ones((H, W), int)}}, "uint32"),
    "extra reserved R": ({"extra": {"R": np.zeros((H, W))}}, "reserved"),
    "extra reserved stats": ({"extra": {"stderr.G": np.zeros((H, W))}}, "reserved"),
    "extra empty name": ({"extra": {"": np.zeros((H, W))}}, "non-empty"),
    "attribute NaN": ({"attributes": {"q": float("nan")}}, "non-finite"),
    "attribute key": ({"attributes": {"options": {1: "a"}}}, "keys must be strings"),
    "attribute type": ({"attributes": {"blob": b"bytes"}}, "unsupported type"),
}


@pytest.mark.parametrize("case", list(BAD_WRITES))
def test_invalid_input_raises_and_writes_nothing(tmp_path, case):
    kwargs, message = BAD_WRITES[case]
    kwargs = {"rgb": _image(), **kwargs}
    path = tmp_path / "image.exr"
    with pytest.raises(ValueError, match=message):
        write_exr(path, kwargs.pop("rgb"), **kwargs)
    assert list(tmp_path.iterdir()) == []


def test_missing_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        write_exr(tmp_path / "no" / "such" / "image.exr", _image())


class _FailingFile:
    """Stands in for OpenEXR.File: writes part of a file, then fails."""

    def __init__(self, *args, **kwargs):
        pass

    def write(self, stream):
        stream.write(b"\x76\x2f\x31\x01 half a file")
        raise RuntimeError("disk full (simulated)")


class _FailingOpenEXR:
    """The OpenEXR module with a File whose write fails midway."""

    File = _FailingFile

    def __getattr__(self, name):
        return getattr(OpenEXR, name)


def test_failure_midway_leaves_no_file(tmp_path, monkeypatch):
    monkeypatch.setattr(exr, "OpenEXR", _FailingOpenEXR())
    path = tmp_path / "image.exr"
    with pytest.raises(RuntimeError, match="simulated"):
        write_exr(path, _image())
    assert list(tmp_path.iterdir()) == []


def test_failure_midway_keeps_previous_file(tmp_path, monkeypatch):
    path = tmp_path / "image.exr"
    write_exr(path, _image(0), attributes={"run": 1})
    before = path.read_bytes()
    monkeypatch.setattr(exr, "OpenEXR", _FailingOpenEXR())
    with pytest.raises(RuntimeError, match="simulated"):
        write_exr(path, _image(1), attributes={"run": 2})
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert read_exr(path).attributes == {"run": 1}
    assert list(tmp_path.iterdir()) == [path]


# --- sRGB and PNG previews --------------------------------------------------------


def test_srgb_known_values():
    assert srgb_encode(0.0) == 0.0
    assert srgb_encode(1.0) == pytest.approx(1.0, abs=1e-12)
    assert srgb_encode(0.5) == pytest.approx(0.735356983052449, abs=1e-12)
    # At the threshold the linear segment applies; the two segments nearly meet.
    threshold = 0.0031308
    assert srgb_encode(threshold) == pytest.approx(12.92 * threshold, rel=1e-15)
    above = np.nextafter(threshold, 1.0)
    assert srgb_encode(above) == pytest.approx(12.92 * threshold, rel=1e-6)
    assert srgb_encode(0.001) == pytest.approx(0.01292, rel=1e-15)
    assert srgb_encode(0.18) == pytest.approx(1.055 * 0.18 ** (1 / 2.4) - 0.055)


def test_srgb_is_monotonic_elementwise_and_keeps_float32():
    x = np.linspace(-0.1, 1.5, 2001)
    y = srgb_encode(x)
    assert y.shape == x.shape and y.dtype == np.float64
    assert np.all(np.diff(y) > 0)
    assert srgb_encode(x.astype(np.float32)).dtype == np.float32
    grid = srgb_encode(np.array([[0.0, 0.5], [1.0, 0.25]]))
    assert grid.shape == (2, 2) and grid[0, 1] == srgb_encode(0.5)


def test_preview_exposure_clamp_and_quantisation():
    rgb = np.zeros((1, 4, 3), np.float32)
    rgb[0, :, 0] = [-1.0, 0.25, 2.0, 1.0]
    pixels = preview_srgb8(rgb)
    assert pixels.dtype == np.uint8 and pixels.shape == (1, 4, 3)
    assert pixels[0, :, 0].tolist() == [0, 137, 255, 255]  # 0.25 -> 0.5371 -> 137
    assert preview_srgb8(rgb, exposure=1.0)[0, 1, 0] == preview_srgb8(rgb * 2)[0, 1, 0]
    assert preview_srgb8(rgb, exposure=1.0)[0, 1, 0] == round(255 * srgb_encode(0.5))


def test_png_preview_is_readable(tmp_path):
    path = tmp_path / "preview.png"
    rgb = np.abs(_image())
    write_png_preview(path, rgb, exposure=-1.0)
    read = plt.imread(path)  # an independent decoder (matplotlib's, libpng's rules)
    assert read.shape == (H, W, 3)  # 8-bit RGB, no alpha
    expected = preview_srgb8(rgb, exposure=-1.0)
    np.testing.assert_array_equal(np.rint(read * 255), expected)
    data = path.read_bytes()
    assert b"sRGB" in data and b"tEXtDescription\x00mcrender preview" in data
    assert list(tmp_path.iterdir()) == [path]


def test_png_preview_rejects_nan_and_writes_nothing(tmp_path):
    with pytest.raises(ValueError, match="non-finite"):
        write_png_preview(tmp_path / "preview.png", _nan_rgb())
    with pytest.raises(ValueError, match="shape"):
        write_png_preview(tmp_path / "preview.png", np.zeros((H, W)))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("shape", [(1, 1), (3, 5), (17, 2)])
def test_png_encoder_round_trips_through_an_independent_decoder(tmp_path, shape):
    from mcrender.io.images import encode_png

    pixels = np.random.default_rng(7).integers(0, 256, shape + (3,), dtype=np.uint8)
    path = tmp_path / "p.png"
    path.write_bytes(encode_png(pixels, {"Title": "x"}))
    np.testing.assert_array_equal(np.rint(plt.imread(path) * 255), pixels)
    with pytest.raises(ValueError, match="uint8"):
        encode_png(pixels.astype(np.float32))
