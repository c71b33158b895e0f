import numpy as np
import pytest

from shelfscan import geometry
from shelfscan.compartment import load_compartments
from shelfscan.errors import FrameError, InputError
from shelfscan.io import outputs, tum
from shelfscan.io.images import decode_depth, encode_depth


def _fields(data, step, encoding, big, h, w):
    return dict(encoding=encoding, height=h, width=w, step=step, is_bigendian=big, data=data)


@pytest.mark.parametrize("encoding", ["16UC1", "32FC1"])
@pytest.mark.parametrize("big", [False, True])
@pytest.mark.parametrize("padding", [0, 6])
def test_depth_roundtrip_honours_step_and_endianness(encoding, big, padding):
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.3, 3.0, (5, 7)).astype(np.float32)
    depth[1, 2] = np.nan
    data, step = encode_depth(depth, encoding, is_bigendian=big, row_padding=padding)
    assert step == 7 * (2 if encoding == "16UC1" else 4) + padding
    back = decode_depth(**_fields(data, step, encoding, big, 5, 7))
    tol = 0.0005 if encoding == "16UC1" else 0.0
    np.testing.assert_allclose(back, depth, atol=tol + 1e-7)
    assert np.isnan(back[1, 2])


def test_big_endian_bytes_are_read_as_big_endian():
    data = np.array([0x01, 0x02], np.uint8)  # 0x0102 = 258 mm big-endian, 0x0201 = 513 little-endian
    assert decode_depth(**_fields(data, 2, "16UC1", True, 1, 1))[0, 0] == pytest.approx(0.258)
    assert decode_depth(**_fields(data, 2, "16UC1", False, 1, 1))[0, 0] == pytest.approx(0.513)


def test_invalid_depth_values_become_nan():
    raw = np.array([[np.nan, 0.0, -1.0, np.inf, 1.5]], np.float32)
    out = decode_depth(**_fields(raw.view(np.uint8).reshape(-1), 20, "32FC1", False, 1, 5))
    assert np.isnan(out[0, :4]).all() and out[0, 4] == 1.5


def test_bad_images_raise_frame_errors():
    with pytest.raises(FrameError, match="rgb8") as info:
        decode_depth(**_fields(np.zeros(12, np.uint8), 6, "rgb8", False, 2, 2))
    assert info.value.reason == "unsupported_encoding"
    with pytest.raises(FrameError, match="bytes") as info:
        decode_depth(**_fields(np.zeros(5, np.uint8), 4, "16UC1", False, 2, 2))
    assert info.value.reason == "broken_image"
    with pytest.raises(FrameError, match="step"):
        decode_depth(**_fields(np.zeros(8, np.uint8), 2, "16UC1", False, 2, 2))


def test_tum_roundtrip_keeps_nanoseconds(tmp_path):
    rng = np.random.default_rng(3)
    stamps = np.array([1_700_000_000_123_456_789, 1_700_000_001_000_000_001])
    poses = np.array([geometry.from_euler(rng.normal(size=3), roll=0.1, pitch=-0.2, yaw=2.0) for _ in stamps])
    tum.write_tum(tmp_path / "t.tum", stamps, poses)
    s, p = tum.read_tum(tmp_path / "t.tum")
    np.testing.assert_array_equal(s, stamps)
    np.testing.assert_allclose(p, poses, atol=1e-8)
    (tmp_path / "bad.tum").write_text("1.0 2 3\n")
    with pytest.raises(InputError, match=r"bad.tum:1: expected 8 fields"):
        tum.read_tum(tmp_path / "bad.tum")


def test_ply_roundtrip(tmp_path):
    pts = np.random.default_rng(0).normal(size=(10, 3))
    outputs.write_ply(tmp_path / "c.ply", pts, normals=-pts, scalars={"hits": np.arange(10)})
    back = outputs.read_ply(tmp_path / "c.ply")
    np.testing.assert_allclose(np.column_stack([back["x"], back["y"], back["z"]]), pts, atol=1e-6)
    np.testing.assert_allclose(back["nx"], -pts[:, 0], atol=1e-6)
    np.testing.assert_array_equal(back["hits"], np.arange(10))


@pytest.mark.parametrize(
    "text, match",
    [
        ("shelves: []", "missing top-level key 'compartments'"),
        ("compartments: []", "non-empty list"),
        ("compartments:\n  - size: [1, 2, 3]", r"compartments\[0\]\.frame_id"),
        ("compartments:\n  - frame_id: a\n    size: [1, 2]", r"compartments\[0\]\.size"),
        ("compartments:\n  - frame_id: a\n    size: [1, -2, 3]", r"compartments\[0\]\.size\[1\]"),
        ("compartments:\n  - frame_id: a\n    size: [1, x, 3]", r"compartments\[0\]\.size\[1\]"),
        ("compartments:\n  - {frame_id: a, size: [1, 2, 3]}\n  - {frame_id: a, size: [1, 2, 3]}", "listed twice"),
        ("compartments: [", "not valid YAML"),
    ],
)
def test_compartments_file_errors_name_the_field(tmp_path, text, match):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises(InputError, match=match):
        load_compartments(path)


def test_compartments_file_fixed_format(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(
        "compartments:\n  - frame_id: rack_a_c3   # comment\n    size: [1.0, 0.45, 0.30]\n"
        "  - frame_id: /rack_a_c4\n    size: [1, 1, 1]\n"
    )
    a, b = load_compartments(path)
    assert (a.frame_id, a.width_m, a.depth_m, a.height_m) == ("rack_a_c3", 1.0, 0.45, 0.30)
    assert b.frame_id == "rack_a_c4"
