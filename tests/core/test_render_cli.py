"""``tagvio render``: the PNG it writes is the Renderer's frame; bad input exits 1 with one line."""

from __future__ import annotations

import cv2
import numpy as np
from conftest import REPO

from apps.render_cli import main
from tagvio.camera_model import load_camera
from tagvio.geometry import transform_from_pq
from tagvio.render import Effects, Renderer
from tagvio.tagmap import load_map

MAP = str(REPO / "configs" / "maps" / "seed-737.yaml")


def test_render_writes_the_renderer_frame(tmp_path, capsys) -> None:
    """Same map, camera, pose, noise and seed: the CLI's PNG equals Renderer.render byte for byte."""
    out = tmp_path / "frame.png"
    q = np.array([0.9990482, 0.0436194, 0.0, 0.0])  # 5 deg about x
    pose = "2.45,1.72,-1.0," + ",".join(f"{v:.7f}" for v in q)
    rc = main(
        [
            "--map",
            MAP,
            "--camera",
            "hr01-d435",
            "--pose",
            pose,
            "--out",
            str(out),
            "--noise",
            "3",
            "--seed",
            "4",
        ]
    )
    assert rc == 0
    assert "wrote" in capsys.readouterr().out
    img = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    cam = load_camera(REPO / "configs" / "cameras" / "hr01-d435.yaml")
    ref = Renderer(load_map(MAP), cam, Effects(noise_sigma=3.0), seed=4).render(
        transform_from_pq([2.45, 1.72, -1.0], q / np.linalg.norm(q)), v_W=np.zeros(3), w_C=np.zeros(3)
    )
    assert img.shape == (480, 720)
    assert np.array_equal(img, ref)


def test_render_bad_input(tmp_path, capsys) -> None:
    out = str(tmp_path / "x.png")
    assert main(["--map", MAP, "--pose", "1,2,3", "--out", out]) == 1
    assert "--pose" in capsys.readouterr().err
    assert main(["--map", MAP, "--camera", "no-such-camera", "--pose", "1,1,-1,1,0,0,0", "--out", out]) == 1
    assert "unknown camera" in capsys.readouterr().err
    assert main(["--map", str(tmp_path / "none.yaml"), "--pose", "1,1,-1,1,0,0,0", "--out", out]) == 1
    assert main(["--map", MAP, "--pose", "1,1,-1,1,0,0,0", "--out", out, "--vignetting", "2"]) == 1
