"""Camera intrinsics (servo.intrinsics) on synthetic views of a board rendered by a known K
and known poses (warpPerspective of a drawn board, 2x supersampled): the recovered K against
the one that made the images; the detected corners against cv2.projectPoints of the true
pose (an independent computation); refusals."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from servo.intrinsics import (
    Charuco,
    Checkerboard,
    Intrinsics,
    board_points_mm,
    calibrate_intrinsics,
    calibrate_intrinsics_folder,
    detect_board,
    load_intrinsics,
    main,
    save_intrinsics,
)

K_TRUE = np.array([[820.0, 0.0, 326.3], [0.0, 812.0, 236.8], [0.0, 0.0, 1.0]])
SIZE = (640, 480)
S_PX = 40  # texture pixels per board square
MARGIN_PX = 40
SQUARE_MM = 3.0


def _checker_texture(squares: tuple[int, int]) -> np.ndarray:
    sx, sy = squares
    t = np.full((sy * S_PX + 2 * MARGIN_PX, sx * S_PX + 2 * MARGIN_PX), 255, np.uint8)
    for j in range(sy):
        for i in range(sx):
            if (i + j) % 2 == 0:
                y0, x0 = MARGIN_PX + j * S_PX, MARGIN_PX + i * S_PX
                t[y0:y0 + S_PX, x0:x0 + S_PX] = 0
    return t


def _charuco_texture(p: Charuco) -> np.ndarray:
    sx, sy = p.squares
    return p.board().generateImage((sx * S_PX + 2 * MARGIN_PX, sy * S_PX + 2 * MARGIN_PX),
                                   marginSize=MARGIN_PX, borderBits=1)


def _poses(n: int, rng) -> list[tuple[np.ndarray, np.ndarray]]:
    """Board poses (rvec, tvec mm) with the board's centre about 70 mm ahead, tilted up to
    35 deg; the board origin is its first inner corner's square corner (texture margin)."""
    out = []
    for k in range(n):
        ax = np.radians(rng.uniform(-35, 35))
        ay = np.radians(rng.uniform(-35, 35))
        az = np.radians(rng.uniform(-15, 15))
        R = (cv2.Rodrigues(np.array([ax, 0.0, 0.0]))[0] @ cv2.Rodrigues(np.array([0.0, ay, 0.0]))[0]
             @ cv2.Rodrigues(np.array([0.0, 0.0, az]))[0])
        centre = np.array([rng.uniform(-6, 6), rng.uniform(-4, 4), 70.0 + 5.0 * (k % 3)])
        half = np.array([5.0 * SQUARE_MM, 3.5 * SQUARE_MM, 0.0])
        t = centre - R @ half
        out.append((cv2.Rodrigues(R)[0].ravel(), t))
    return out


def _render(texture: np.ndarray, rvec, tvec, K: np.ndarray, rng, *, noise: float = 1.5):
    """The board seen by camera K at pose (rvec, tvec): board (X, Y) mm is texture pixel
    (MARGIN + X / SQUARE_MM * S_PX - 0.5, ...), pixel centres at integers."""
    R = cv2.Rodrigues(np.asarray(rvec, float))[0]
    s = S_PX / SQUARE_MM
    A = np.array([[s, 0, MARGIN_PX - 0.5], [0, s, MARGIN_PX - 0.5], [0, 0, 1.0]])
    K2 = np.array([[2, 0, 0.5], [0, 2, 0.5], [0, 0, 1.0]]) @ K  # 2x supersampled camera
    H = K2 @ np.column_stack([R[:, 0], R[:, 1], tvec]) @ np.linalg.inv(A)
    big = cv2.warpPerspective(texture, H, (2 * SIZE[0], 2 * SIZE[1]), flags=cv2.INTER_LINEAR,
                              borderValue=128)
    img = cv2.resize(big, SIZE, interpolation=cv2.INTER_AREA).astype(float)
    img = 40 + img * (170 / 255) + rng.normal(0, noise, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


PATTERN = Checkerboard((9, 6), SQUARE_MM)


@pytest.fixture(scope="module")
def views():
    rng = np.random.default_rng(3)
    tex = _checker_texture((10, 7))
    poses = _poses(12, rng)
    return poses, [_render(tex, r, t, K_TRUE, rng) for r, t in poses]


def test_detected_corners_match_the_true_projection(views):
    poses, images = views
    obj = board_points_mm(PATTERN) + np.array([SQUARE_MM, SQUARE_MM, 0], np.float32)
    for (r, t), img in zip(poses[:4], images[:4], strict=True):
        found = detect_board(img, PATTERN)
        assert found is not None
        proj, _ = cv2.projectPoints(obj, r, t, K_TRUE, None)
        err = np.linalg.norm(found[1] - proj.reshape(-1, 2), axis=1)
        assert err.mean() < 0.15 and err.max() < 0.3, (err.mean(), err.max())


def test_recovers_the_known_K(views):
    _, images = views
    intr = calibrate_intrinsics(images, pattern=PATTERN)
    print("K", intr.K.round(2).tolist(), "rms", intr.rms_px, "dist", intr.dist.round(4))
    assert intr.n_views == 12 and intr.image_size_px == SIZE
    assert intr.rms_px < 0.1
    np.testing.assert_allclose(np.diag(intr.K)[:2], np.diag(K_TRUE)[:2], rtol=3e-3)
    np.testing.assert_allclose(intr.K[:2, 2], K_TRUE[:2, 2], atol=1.5)
    assert np.all(np.abs(intr.dist[:2]) < 0.05)


def test_recovers_K_from_a_charuco_board():
    rng = np.random.default_rng(4)
    p = Charuco((10, 7), SQUARE_MM, 2.2, "DICT_4X4_50")
    tex = _charuco_texture(p)
    poses = _poses(10, rng)
    images = [_render(tex, r, t, K_TRUE, rng) for r, t in poses]
    intr = calibrate_intrinsics(images, pattern=p)
    print("charuco K", intr.K.round(2).tolist(), "rms", intr.rms_px, "views", intr.n_views)
    assert intr.n_views >= 8
    np.testing.assert_allclose(np.diag(intr.K)[:2], np.diag(K_TRUE)[:2], rtol=5e-3)
    np.testing.assert_allclose(intr.K[:2, 2], K_TRUE[:2, 2], atol=2.5)


def test_too_few_views_are_refused(views):
    _, images = views
    with pytest.raises(ValueError, match="found in 3 of 3 images, need min_views=5"):
        calibrate_intrinsics(images[:3], pattern=PATTERN)


def test_a_wrong_pattern_size_is_refused(views):
    _, images = views
    with pytest.raises(ValueError, match=r"10 x 7 inner corners.*found in 0 of 6.*pattern size"):
        calibrate_intrinsics(images[:6], pattern=Checkerboard((10, 7), SQUARE_MM))


@pytest.mark.parametrize(("make", "match"), [
    (lambda: Checkerboard((1, 6), 3.0), "inner_corners"),
    (lambda: Checkerboard((9, 6), 0.0), "square_mm"),
    (lambda: Charuco((5, 5), 3.0, 3.5), "marker_mm"),
    (lambda: Charuco((5, 5), 3.0, 2.0, "DICT_NOPE"), "dictionary"),
])
def test_bad_patterns_are_named(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_bad_inputs_are_named(views):
    _, images = views
    with pytest.raises(ValueError, match="images is empty"):
        calibrate_intrinsics([], pattern=PATTERN)
    with pytest.raises(ValueError, match="one size"):
        calibrate_intrinsics([images[0], images[1][:100]], pattern=PATTERN, min_views=3)
    with pytest.raises(ValueError, match="min_views"):
        calibrate_intrinsics(images, pattern=PATTERN, min_views=1)


def test_folder_json_round_trip_and_cli(views, tmp_path, capsys):
    _, images = views
    for i, im in enumerate(images[:8]):
        cv2.imwrite(str(tmp_path / f"view{i:02d}.png"), im)
    (tmp_path / "notes.txt").write_text("not an image")
    intr = calibrate_intrinsics_folder(tmp_path, pattern=PATTERN)
    assert intr.sources == [f"view{i:02d}.png" for i in range(8)]
    p = save_intrinsics(tmp_path / "out" / "left.intrinsics.json", intr)
    back = load_intrinsics(p)
    np.testing.assert_allclose(back.K, intr.K)
    np.testing.assert_allclose(back.dist, intr.dist)
    assert back.rms_px == intr.rms_px and back.image_size_px == SIZE
    assert json.loads(p.read_text())["pattern"]["inner_corners"] == [9, 6]
    out = tmp_path / "cli.json"
    assert main([str(tmp_path), "--out", str(out), "--checkerboard", "9", "6",
                 "--square-mm", "3"]) == 0
    assert "8 views" in capsys.readouterr().out and out.is_file()
    assert main([str(tmp_path), "--out", str(out), "--checkerboard", "8", "6",
                 "--square-mm", "3"]) == 1
    with pytest.raises(SystemExit) as e:
        main([str(tmp_path), "--out", str(out), "--charuco", "5", "5", "--square-mm", "3"])
    assert e.value.code == 2


def test_malformed_files_are_refused(tmp_path):
    with pytest.raises(ValueError, match="cannot be read"):
        load_intrinsics(tmp_path / "none.json")
    p = tmp_path / "bad.json"
    p.write_text("{")
    with pytest.raises(ValueError, match="not JSON"):
        load_intrinsics(p)
    p.write_text(json.dumps({"format": "laser-console/intrinsics/1", "K": [[1, 0], [0, 1]],
                             "dist": [0, 0, 0, 0, 0], "rms_px": 0.1,
                             "image_size_px": [640, 480], "n_views": 5}))
    with pytest.raises(ValueError, match="K must be"):
        load_intrinsics(p)
    with pytest.raises(ValueError, match="format"):
        Intrinsics.from_json({"K": 1})
