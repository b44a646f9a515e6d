"""Any folder of images with an intrinsics file; resizing and flipping conventions."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from hrjax.data import FolderPairs, folder_frames, make_frame_reader, make_pair_source
from hrjax.data import synthetic as S
from hrjax.errors import HrjaxError
from hrjax.geometry import backproject

H0, W0 = 64, 208


@pytest.fixture(scope="module")
def rendered():
    scene = S.make_scene(4)
    poses = S.make_trajectory(3, 4)
    K = S.kitti_like_intrinsics(H0, W0)
    return K, [S.render(scene, T, K, H0, W0) for T in poses]


@pytest.fixture()
def folder(tmp_path, rendered):
    K, frames = rendered
    images = tmp_path / "frames"
    images.mkdir()
    for i, (image, _) in enumerate(frames):
        cv2.imwrite(str(images / f"frame_{i:03d}.png"), np.round(image[..., ::-1] * 255).astype(np.uint8))
    (images / "notes.txt").write_text("not an image")
    np.savetxt(tmp_path / "K.txt", K)
    return images


def test_pairs_and_intrinsics_formats(tmp_path, folder, rendered):
    K, frames = rendered
    row = " ".join(f"{x:.10e}" for x in np.hstack([K, np.zeros((3, 1))]).reshape(-1))
    (tmp_path / "calib.txt").write_text(f"P0: {row}\nP1: {row}\nP2: {row}\nP3: {row}\n")
    (tmp_path / "norm.txt").write_text(
        f"{K[0, 0] / W0} {K[1, 1] / H0} {(K[0, 2] + 0.5) / W0} {(K[1, 2] + 0.5) / H0}\n"
    )
    for intrinsics in ("K.txt", "calib.txt", "norm.txt"):
        source = make_pair_source(dataset="folder", root=str(folder), intrinsics_file=str(tmp_path / intrinsics),
                                  height=H0, width=W0)
        assert len(source) == 2
        example = source.load(1)
        np.testing.assert_allclose(example["K"], K, rtol=1e-6)
        np.testing.assert_allclose(example["target"], frames[2][0], atol=0.5 / 255 + 1e-6)
        np.testing.assert_allclose(example["reference"], frames[1][0], atol=0.5 / 255 + 1e-6)


def test_resize_scales_intrinsics_like_a_render_at_that_size(tmp_path, folder, rendered):
    """Loaded at half size, K equals the renderer's own K at that size (closed form) and the
    image is close to a direct render with it."""
    source = FolderPairs(folder, tmp_path / "K.txt", H0 // 2, W0 // 2)
    example = source.load(0)
    K_half = S.kitti_like_intrinsics(H0 // 2, W0 // 2)
    np.testing.assert_allclose(example["K"], K_half, rtol=1e-6)
    direct, _ = S.render(S.make_scene(4), S.make_trajectory(3, 4)[1], K_half, H0 // 2, W0 // 2)
    difference = np.abs(example["target"] - direct).mean(-1)
    assert np.median(difference) < 0.01
    # Monodepth2's c' = c * s would shift the principal point by a quarter pixel here.
    assert abs(example["K"][0, 2] - rendered[0][0, 2] * 0.5) == pytest.approx(0.25, abs=1e-5)


def test_flip_mirrors_images_and_principal_point(tmp_path, folder, rendered):
    K, frames = rendered
    source = FolderPairs(folder, tmp_path / "K.txt", H0, W0)
    plain, flipped = source.load(0, flip=False), source.load(0, flip=True)
    np.testing.assert_array_equal(flipped["target"], plain["target"][:, ::-1])
    np.testing.assert_array_equal(flipped["reference"], plain["reference"][:, ::-1])
    assert flipped["K"][0, 2] == pytest.approx((W0 - 1) - plain["K"][0, 2])
    # Geometry of the mirror: the mirrored depth map back-projected with the flipped K is the
    # original point cloud with x negated (pixel-centre convention, exact).
    depth = frames[0][1]
    points = np.asarray(backproject(depth, np.asarray(K, np.float32)))
    mirrored = np.asarray(backproject(depth[:, ::-1], flipped["K"]))
    np.testing.assert_allclose(mirrored[:, ::-1] * [-1, 1, 1], points, rtol=1e-5, atol=1e-4)


def test_frame_reader_order(tmp_path, folder, rendered):
    reader = folder_frames(folder, tmp_path / "K.txt", H0, W0)
    assert reader.names == ["frame_000", "frame_001", "frame_002"]
    assert reader.poses is None
    np.testing.assert_allclose(list(reader)[2], rendered[1][2][0], atol=0.5 / 255 + 1e-6)
    same = make_frame_reader("folder", folder, H0, W0, intrinsics_file=tmp_path / "K.txt")
    assert same.paths == reader.paths
    np.testing.assert_array_equal(same.K, np.broadcast_to(rendered[0].astype(np.float32), (3, 3, 3)))
    with pytest.raises(HrjaxError, match="a sequence is required"):
        make_frame_reader("kitti_odom", folder, H0, W0)


def test_bad_folders(tmp_path, folder):
    with pytest.raises(HrjaxError, match="image folder not found"):
        FolderPairs(tmp_path / "missing", tmp_path / "K.txt", 8, 8)
    (tmp_path / "empty").mkdir()
    with pytest.raises(HrjaxError, match="no images"):
        FolderPairs(tmp_path / "empty", tmp_path / "K.txt", 8, 8)
    with pytest.raises(HrjaxError, match="needs an intrinsics file"):
        make_pair_source(dataset="folder", root=str(folder))
    (tmp_path / "bad.txt").write_text("1 2\n")
    with pytest.raises(HrjaxError, match=r"bad\.txt: unknown intrinsics format"):
        FolderPairs(folder, tmp_path / "bad.txt", 8, 8)
    cv2.imwrite(str(folder / "frame_003.png"), np.zeros((H0 + 1, W0, 3), np.uint8))
    source = FolderPairs(folder, tmp_path / "K.txt", 8, 8)
    with pytest.raises(HrjaxError, match=rf"frame_003\.png: image is {W0}x{H0 + 1}, expected {W0}x{H0}"):
        source.load(2)
    (folder / "frame_003.png").write_bytes(b"not a png")
    with pytest.raises(HrjaxError, match=r"cannot decode image .*frame_003\.png"):
        source.load(2)
    with pytest.raises(HrjaxError, match="unknown dataset 'kitti'"):
        make_pair_source(dataset="kitti", root=str(folder))
    with pytest.raises(HrjaxError, match="unknown argument"):
        make_pair_source(dataset="folder", root=str(folder), intrinsics="x")
    with pytest.raises(HrjaxError, match="make-synthetic --out"):
        make_pair_source(dataset="synthetic", root=str(tmp_path / "nothing"))
