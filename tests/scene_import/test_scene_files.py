"""Reading a real scene's files: formats, the observation they make, and every validation error."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from pipeline.keypoints.proposal import propose_keypoints
from pipeline.observation.files import (
    SceneImportError,
    depth_points,
    load_scene,
    read_depth,
    read_extrinsics,
    read_intrinsics,
    read_masks,
)


def _load(scene, **kw):
    args = dict(rgb=scene.rgb, depth=scene.depth_png, intrinsics=scene.K_txt, instruction="stack the blocks")
    args.update(kw)
    return load_scene(args.pop("rgb"), args.pop("depth"), args.pop("intrinsics"), args.pop("instruction"), **args)


def test_png_mm_round_trip_sizes_K_T_depth_and_points(scene):
    sf = _load(scene, extrinsics=scene.T_txt, masks=scene.masks)
    obs = sf.observation
    assert obs.rgb.shape == scene.obs.rgb.shape and np.array_equal(obs.rgb, scene.obs.rgb)
    assert (obs.camera.width, obs.camera.height) == (320, 240)
    np.testing.assert_allclose(obs.camera.K, scene.obs.camera.K, atol=1e-12)
    np.testing.assert_allclose(obs.camera.T_world_cam, scene.obs.camera.T_world_cam, atol=1e-12)
    assert obs.depth.dtype == np.float32
    assert np.max(np.abs(obs.depth - scene.obs.depth)) <= 0.0005 + 1e-6, "png-mm within 1 mm"
    assert not sf.camera_framed
    valid = int(np.count_nonzero(obs.depth > 0))
    pts = depth_points(obs)
    assert pts.shape == (valid, 3) and np.all(np.isfinite(pts))
    assert obs.instance_names == scene.obs.instance_names
    assert np.array_equal(obs.instance_masks, scene.obs.instance_masks)
    assert obs.backend == "import:files" and obs.task == ""


def test_npy_json_K_and_label_image_are_equivalent(scene):
    a = _load(scene, extrinsics=scene.T_txt, masks=scene.masks).observation
    b = _load(scene, depth=scene.depth_npy, depth_format="npy-m", intrinsics=scene.K_json, extrinsics=scene.T_txt,
              masks=[scene.labels]).observation
    np.testing.assert_allclose(b.camera.K, a.camera.K, atol=1e-9)
    assert np.array_equal(b.depth, scene.obs.depth)
    assert b.instance_names == a.instance_names and np.array_equal(b.instance_masks, a.instance_masks)


def test_raw_u16_needs_size_and_reads_it(scene, tmp_path):
    raw = tmp_path / "depth.raw"
    np.round(scene.obs.depth * 1000).astype("<u2").tofile(raw)
    obs = _load(scene, depth=raw, depth_format="raw-u16-mm", size="320x240").observation
    assert np.max(np.abs(obs.depth - scene.obs.depth)) <= 0.0005 + 1e-6
    with pytest.raises(SceneImportError, match=r"depth\.raw: size: .*--size"):
        _load(scene, depth=raw, depth_format="raw-u16-mm")
    with pytest.raises(SceneImportError, match=r"depth\.raw: size: .*bytes"):
        read_depth(raw, "raw-u16-mm", (300, 240))


def test_camera_framed_without_extrinsics(scene):
    sf = _load(scene)
    assert sf.camera_framed
    assert np.array_equal(sf.observation.camera.T_world_cam, np.eye(4))
    pts = depth_points(sf.observation)
    v, u = np.nonzero(sf.observation.depth > 0)
    np.testing.assert_allclose(pts[:, 2], sf.observation.depth[v, u], rtol=1e-6)  # z = depth in the camera frame


def test_intrinsics_and_extrinsics_formats(tmp_path):
    K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    (tmp_path / "k1.txt").write_text("# K\n500, 0, 320\n0, 510, 240\n0, 0, 1\n")
    (tmp_path / "k2.json").write_text(json.dumps({"K": K.tolist()}))
    (tmp_path / "k3.json").write_text(json.dumps({"fx": 500, "fy": 510, "cx": 320, "cy": 240, "width": 640}))
    (tmp_path / "k4.json").write_text(json.dumps(K.tolist()))
    for name in ("k1.txt", "k2.json", "k3.json", "k4.json"):
        np.testing.assert_array_equal(read_intrinsics(tmp_path / name, 640, 480), K)
    T = np.eye(4)
    T[:3, 3] = [0.5, 0.1, 0.6]
    (tmp_path / "t1.txt").write_text("\n".join(" ".join(map(str, r)) for r in T[:3]))  # 3x4 accepted
    (tmp_path / "t2.json").write_text(json.dumps({"T_world_cam": T.tolist()}))
    for name in ("t1.txt", "t2.json"):
        np.testing.assert_array_equal(read_extrinsics(tmp_path / name), T)


@pytest.mark.parametrize("K, field, words", [
    ([[0, 0, 160], [0, 300, 120], [0, 0, 1]], r"K\.fx/fy", "singular"),
    ([[300, 0, 160], [0, -300, 120], [0, 0, 1]], r"K\.fx/fy", "> 0"),
    ([[300, 0, 500], [0, 300, 120], [0, 0, 1]], r"K\.cx/cy", "inside the 320x240 image"),
    ([[300, 0, 160], [0, 300, 120], [0, 0, 2]], "K", r"\[0, 0, 1\]"),
    ([[300, 0, 160], [0, 300, 120]], "K", "3x3 matrix, got 6 numbers"),
])
def test_bad_intrinsics_name_file_and_field(tmp_path, K, field, words):
    p = tmp_path / "bad_K.json"
    p.write_text(json.dumps({"K": K}))
    with pytest.raises(SceneImportError, match=rf"bad_K\.json: {field}: .*{words}"):
        read_intrinsics(p, 320, 240)


def test_intrinsics_for_another_resolution(tmp_path):
    p = tmp_path / "K.json"
    p.write_text(json.dumps({"fx": 300, "fy": 300, "cx": 160, "cy": 120, "width": 640, "height": 480}))
    with pytest.raises(SceneImportError, match=r"K\.json: width: .*640x480.*320x240.*scale K"):
        read_intrinsics(p, 320, 240)


@pytest.mark.parametrize("T, field, words", [
    (np.diag([1.0, 1.0, 2.0, 1.0]), r"T_world_cam\.R", "not a rotation"),
    (np.array([[1, 0, 0, 500], [0, 1, 0, 100], [0, 0, 1, 600], [0, 0, 0, 1.0]]), r"T_world_cam\.t", "millimetres"),
    (np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1.0]]), "T_world_cam", "last row"),
])
def test_bad_extrinsics(tmp_path, T, field, words):
    p = tmp_path / "T.txt"
    np.savetxt(p, T)
    with pytest.raises(SceneImportError, match=rf"T\.txt: {field}: .*{words}"):
        read_extrinsics(p)


def test_depth_in_the_wrong_unit_says_which_unit(scene, tmp_path):
    metres_png = tmp_path / "metres.png"
    cv2.imwrite(str(metres_png), np.where(scene.obs.depth > 0, 1, 0).astype(np.uint16))  # metres saved as mm
    with pytest.raises(SceneImportError, match=r"metres\.png: depth: .*looks like metres: use --depth-format npy-m"):
        read_depth(metres_png, "png-mm")
    mm_npy = tmp_path / "mm.npy"
    np.save(mm_npy, scene.obs.depth * 1000.0)  # median ~ 800
    with pytest.raises(SceneImportError, match=r"mm\.npy: depth: .*looks like millimetres"):
        read_depth(mm_npy, "npy-m")
    rel = tmp_path / "relative.npy"
    np.save(rel, scene.obs.depth / 100.0)
    with pytest.raises(SceneImportError, match=r"relative\.npy: depth: .*relative depth"):
        read_depth(rel, "npy-m")
    eight = tmp_path / "eight.png"
    cv2.imwrite(str(eight), np.full((24, 32), 200, np.uint8))
    with pytest.raises(SceneImportError, match=r"eight\.png: depth: uint8 .*16-bit"):
        read_depth(eight, "png-mm")
    with pytest.raises(SceneImportError, match=r"depth\.npy: depth: .*npy-m"):
        read_depth(scene.depth_npy, "png-mm")
    zeros = tmp_path / "zeros.npy"
    np.save(zeros, np.zeros((24, 32)))
    with pytest.raises(SceneImportError, match=r"zeros\.npy: depth: no valid pixel"):
        read_depth(zeros, "npy-m")


def test_sizes_that_disagree(scene, tmp_path):
    small = tmp_path / "small_depth.png"
    cv2.imwrite(str(small), np.full((120, 160), 700, np.uint16))
    with pytest.raises(SceneImportError, match=r"small_depth\.png: size: depth is 160x120 but the RGB image .*320x240"):
        _load(scene, depth=small)
    wrong = tmp_path / "cup.png"
    cv2.imwrite(str(wrong), np.full((120, 160), 255, np.uint8))
    with pytest.raises(SceneImportError, match=r"cup\.png: size: mask is 160x120 .*320x240"):
        _load(scene, masks=[wrong])
    with pytest.raises(SceneImportError, match=r"--size: size: 640x480 disagrees"):
        _load(scene, size="640x480")
    with pytest.raises(SceneImportError, match=r"--size: size: expected WIDTHxHEIGHT"):
        _load(scene, size="640*480")


def test_masks_label_image_names_and_empty_mask(tmp_path):
    lab = np.zeros((40, 60), np.uint16)
    lab[5:15, 5:15] = 7
    lab[20:30, 30:50] = 300
    cv2.imwrite(str(tmp_path / "objs.png"), lab)
    bin_ = np.zeros((40, 60), np.uint8)
    bin_[0:10, 40:60] = 255
    cv2.imwrite(str(tmp_path / "mug.png"), bin_)
    inst, names = read_masks([tmp_path / "objs.png", tmp_path / "mug.png"], 60, 40)
    assert names == {1: "objs_7", 2: "objs_300", 3: "mug"}
    assert (inst == 1).sum() == 100 and (inst == 3).sum() == 200 and (inst == 2).sum() == 200
    (tmp_path / "objs.json").write_text(json.dumps({"7": "block", "300": "tray"}))
    _, names = read_masks([tmp_path / "objs.png"], 60, 40)
    assert names == {1: "block", 2: "tray"}
    cv2.imwrite(str(tmp_path / "none.png"), np.zeros((40, 60), np.uint8))
    with pytest.raises(SceneImportError, match=r"none\.png: mask: .*empty"):
        read_masks([tmp_path / "none.png"], 60, 40)


def test_keypoints_on_an_imported_scene_with_holes_and_sloppy_masks(tmp_path):
    """Real-image conditions: another resolution, 30% depth holes, masks dilated past the object."""
    from pipeline.sim import make_world, observe

    obs = observe(make_world("pour", 1, 640, 480))
    d = np.round(obs.depth * 1000).astype(np.uint16)
    d[np.random.default_rng(0).random(d.shape) < 0.3] = 0
    cv2.imwrite(str(tmp_path / "rgb.jpg"), cv2.cvtColor(obs.rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "d.png"), d)
    np.savetxt(tmp_path / "K.txt", obs.camera.K)
    masks = []
    for iid, name in obs.instance_names.items():
        m = cv2.dilate((obs.instance_masks == iid).astype(np.uint8) * 255, np.ones((9, 9), np.uint8))
        cv2.imwrite(str(tmp_path / f"{name}.png"), m)
        masks.append(tmp_path / f"{name}.png")
    imported = load_scene(tmp_path / "rgb.jpg", tmp_path / "d.png", tmp_path / "K.txt", "pour", masks=masks).observation
    kp = propose_keypoints(imported)
    assert kp.count >= 8 and set(kp.object_names) == set(obs.instance_names.values())
    assert np.all(np.isfinite(kp.xyz))
    assert kp.annotated_rgb.shape == imported.rgb.shape and not np.array_equal(kp.annotated_rgb, imported.rgb)
    # Camera-framed: every keypoint lies in front of the camera at its mask's depth.
    assert np.all((kp.xyz[:, 2] > 0.2) & (kp.xyz[:, 2] < 2.0))
