"""KITTI raw loader on a tiny fake raw layout calibrated by the REAL calib_cam_to_cam.txt
(copied into tmp_path at test time, never into the repository)."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from hrjax.data import KittiRawPairs, make_pair_source, raw_split_frames, read_split
from hrjax.errors import HrjaxError

DRIVE = "2011_09_26/2011_09_26_drive_0002_sync"
SIZE = (375, 1242)  # S_rect of 2011_09_26


@pytest.fixture()
def raw_root(tmp_path, kitti_samples):
    root = tmp_path / "raw"
    (root / "2011_09_26").mkdir(parents=True)
    shutil.copy(kitti_samples / "kitti_raw_calib" / "2011_09_26" / "calib_cam_to_cam.txt", root / "2011_09_26")
    for camera in ("image_02", "image_03"):
        folder = root / DRIVE / camera / "data"
        folder.mkdir(parents=True)
        for frame in range(4):
            image = np.full(SIZE + (3,), 200, np.uint8)
            image[:, : SIZE[1] // 2] = 40 * frame  # left half encodes the frame number
            cv2.imwrite(str(folder / f"{frame:010d}.png"), image)
    return root


def _split(tmp_path, lines):
    path = tmp_path / "split.txt"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_pairs_from_split_lines(tmp_path, raw_root):
    split = _split(tmp_path, [f"{DRIVE} 0000000001 l", f"{DRIVE} 2 r", "", f"{DRIVE} 0"])
    source = make_pair_source(dataset="kitti_raw", root=str(raw_root), split_file=str(split), height=96, width=320)
    assert len(source) == 3
    for index, (frame, P_key) in enumerate([(1, 2), (2, 3), (0, 2)]):
        example = source.load(index)
        assert example["target"].shape == (96, 320, 3)
        # the split line names the reference t; the target is t + 1
        assert example["reference"][:, :150].mean() == pytest.approx(40 * frame / 255, abs=1e-5)
        assert example["target"][:, :150].mean() == pytest.approx(40 * (frame + 1) / 255, abs=1e-5)
    sx, sy = 320 / 1242, 96 / 375
    # P_rect_02 and P_rect_03 of the real file, scaled with the pixel-centre convention
    for index, (f, cx, cy) in ((0, (721.5377, 609.5593, 172.854)), (1, (721.5377, 609.5593, 172.854))):
        expected = [[f * sx, 0, (cx + 0.5) * sx - 0.5], [0, f * sy, (cy + 0.5) * sy - 0.5], [0, 0, 1]]
        np.testing.assert_allclose(source.load(index)["K"], expected, rtol=1e-6)
    assert len(source.groups) == 2  # one calibration per (date, camera)
    assert str(source.pairs[1][0]).endswith("image_03/data/0000000002.png")


def test_split_frames_reader(tmp_path, raw_root):
    split = _split(tmp_path, [f"{DRIVE} 3 l", f"{DRIVE} 0 r"])
    reader = raw_split_frames(raw_root, split, 48, 160)
    assert len(reader) == 2 and reader.K.shape == (2, 3, 3)
    assert reader[0][:, :70].mean() == pytest.approx(120 / 255, abs=1e-5)  # frame 3 exists alone
    entries = read_split(split)
    assert [(e.frame, e.camera, e.line) for e in entries] == [(3, 2, 1), (0, 3, 2)]


@pytest.mark.parametrize(
    "line, message",
    [
        (f"{DRIVE} 0000000003 l", r"split\.txt:1: frame not found: .*image_02/data/0000000004\.png"),
        (f"{DRIVE} 0000000009 l", r"split\.txt:1: frame not found: .*0000000009\.png"),
        ("2011_09_26/2011_09_26_drive_0099_sync 1 l", r"frame not found: .*drive_0099_sync"),
        (f"{DRIVE} 1 x", r"split\.txt:1: side must be l or r"),
        (f"{DRIVE}", r"split\.txt:1: expected 'folder frame side'"),
        (f"{DRIVE} one l", r"split\.txt:1: expected 'folder frame side'"),
    ],
)
def test_bad_split_lines(tmp_path, raw_root, line, message):
    with pytest.raises(HrjaxError, match=message):
        KittiRawPairs(raw_root, _split(tmp_path, [line]), 48, 160)


def test_bad_calibration_and_images(tmp_path, raw_root):
    split = _split(tmp_path, [f"{DRIVE} 1 l"])
    calib = raw_root / "2011_09_26" / "calib_cam_to_cam.txt"
    text = calib.read_text()
    # calibration without the needed camera
    calib.write_text("\n".join(l for l in text.splitlines() if not l.startswith("P_rect_02")))
    with pytest.raises(HrjaxError, match=r"calib_cam_to_cam\.txt: no P_rect_02 line for camera 02"):
        KittiRawPairs(raw_root, split, 48, 160)
    calib.unlink()
    with pytest.raises(HrjaxError, match=r"calibration file not found: .*2011_09_26/calib_cam_to_cam\.txt"):
        KittiRawPairs(raw_root, split, 48, 160)
    calib.write_text(text)
    # images of a size the calibration is not for
    folder = raw_root / DRIVE / "image_02" / "data"
    cv2.imwrite(str(folder / "0000000001.png"), np.zeros((370, 1226, 3), np.uint8))
    with pytest.raises(HrjaxError, match=r"0000000001\.png: image is 1226x370 but .*calibrates camera 02 for 1242x375"):
        KittiRawPairs(raw_root, split, 48, 160)
    # a frame of another size inside the drive: raised when loaded
    cv2.imwrite(str(folder / "0000000001.png"), np.zeros(SIZE + (3,), np.uint8))
    cv2.imwrite(str(folder / "0000000002.png"), np.zeros((376, 1241, 3), np.uint8))
    source = KittiRawPairs(raw_root, split, 48, 160)
    with pytest.raises(HrjaxError, match=r"0000000002\.png: image is 1241x376, expected 1242x375"):
        source.load(0)
    with pytest.raises(HrjaxError, match="split file not found"):
        KittiRawPairs(raw_root, tmp_path / "none.txt", 48, 160)
    with pytest.raises(HrjaxError, match="split_file is required"):
        make_pair_source(dataset="kitti_raw", root=str(raw_root))


def test_jpg_frames_are_found(tmp_path, raw_root):
    folder = raw_root / DRIVE / "image_02" / "data"
    for frame in (1, 2):
        image = cv2.imread(str(folder / f"{frame:010d}.png"))
        (folder / f"{frame:010d}.png").unlink()
        cv2.imwrite(str(folder / f"{frame:010d}.jpg"), image)
    source = KittiRawPairs(raw_root, _split(tmp_path, [f"{DRIVE} 1 l"]), 48, 160)
    assert source.pairs[0][1].suffix == ".jpg"
    assert source.load(0)["target"][:, :70].mean() == pytest.approx(80 / 255, abs=0.02)
